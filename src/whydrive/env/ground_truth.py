"""Props seen from a route: nearest prop on each side, and collision of the car with props.

Distances are computed once per route, for every route sample, so that a physics tick only
reads arrays; the exact car-versus-footprint test runs only where a prop is close enough to
be reached.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from whydrive.world.route import Route
from whydrive.world.town import Town, obb_distance

SIDE_RANGE_M = 50.0
"""Nearest-prop distances are capped here: 50 means no prop within 50 m on that side."""
CAR_REACH_M = math.hypot(2.5, 1.0)
"""Half diagonal of highway-env's 5 m x 2 m car."""


@dataclass
class RouteSides:
    left_m: np.ndarray
    right_m: np.ndarray
    clear_m: np.ndarray
    """Distance from each route sample to the nearest prop footprint, either side."""
    candidates: dict[int, list[int]]
    """Props close enough to a sample for a collision (only samples that have any)."""


class PropIndex:
    def __init__(self, town: Town) -> None:
        self.town = town
        self.props = town.props
        self.centers = (np.array([[p.x, p.y] for p in town.props]) if town.props
                        else np.zeros((0, 2)))

    def along(self, route: Route) -> RouteSides:
        n = len(route.x)
        left = np.full(n, SIDE_RANGE_M)
        right = np.full(n, SIDE_RANGE_M)
        clear = np.full(n, SIDE_RANGE_M)
        candidates: dict[int, list[int]] = {}
        if len(self.props):
            lo = np.array([route.x.min(), route.y.min()]) - SIDE_RANGE_M
            hi = np.array([route.x.max(), route.y.max()]) + SIDE_RANGE_M
            near = np.nonzero(np.all((self.centers >= lo) & (self.centers <= hi), axis=1))[0]
            ch, sh = np.cos(route.heading), np.sin(route.heading)
            for k in near:
                p = self.props[k]
                dist = obb_distance(route.x, route.y, p)
                lateral = -sh * (p.x - route.x) + ch * (p.y - route.y)
                is_left = lateral > 0
                np.minimum(left, np.where(is_left, dist, SIDE_RANGE_M), out=left)
                np.minimum(right, np.where(is_left, SIDE_RANGE_M, dist), out=right)
                np.minimum(clear, dist, out=clear)
                for i in np.nonzero(dist < CAR_REACH_M + 4.0)[0]:
                    candidates.setdefault(int(i), []).append(int(k))
        return RouteSides(left, right, clear, candidates)

    def collides(self, x: float, y: float, yaw: float, i: int, d: float,
                 sides: RouteSides) -> bool:
        """Whether the car's footprint at (x, y, yaw) overlaps a prop footprint."""
        # The car is within |d| (+ the sample spacing) of sample i: nothing can be reached.
        if sides.clear_m[i] > abs(d) + CAR_REACH_M + 0.5:
            return False
        for k in sides.candidates.get(i, ()):
            if _overlap(x, y, yaw, 2.5, 1.0, self.props[k]):
                return True
        return False


def _overlap(x: float, y: float, yaw: float, hl: float, hw: float, p) -> bool:
    """Separating-axis test of the car rectangle against a prop rectangle."""
    boxes = ((x, y, yaw, hl, hw), (p.x, p.y, p.yaw, p.length / 2, p.width / 2))
    for bx, by, byaw, _, _ in boxes:
        del bx, by
        for ax_yaw in (byaw, byaw + math.pi / 2):
            ux, uy = math.cos(ax_yaw), math.sin(ax_yaw)
            lo_hi = []
            for cx, cy, cyaw, chl, chw in boxes:
                c = cx * ux + cy * uy
                r = (chl * abs(math.cos(cyaw - ax_yaw)) + chw * abs(math.sin(cyaw - ax_yaw)))
                lo_hi.append((c - r, c + r))
            (a0, a1), (b0, b1) = lo_hi
            if a1 < b0 or b1 < a0:
                return False
    return True
