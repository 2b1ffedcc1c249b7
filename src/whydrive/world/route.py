"""Routes: A* over the lane graph, and the route line the car follows.

A route is a chain of lanes from a start pose to a goal, sampled every `SAMPLE_M` metres
along the lane centres. Each sample carries its heading, signed curvature, maneuver and the
road element it lies on, so that the env reads the ground truth of any point in O(1), and
tracks the car with a local nearest-sample search instead of highway-env's global
closest-lane lookup (which dominated step time in the prototype).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import networkx as nx
import numpy as np

from whydrive.world.geometry import wrap_angle
from whydrive.world.maneuver import Maneuver
from whydrive.world.town import Lane, Town

SAMPLE_M = 0.5
"""Spacing of the route line's samples (metres)."""

CURVATURE_HORIZON_M = 15.0
"""Horizon of the signed curvature ahead reported in the env's ground truth."""


class UnreachableGoal(ValueError):
    """No lane path leads from the start to the goal."""


@dataclass(frozen=True)
class LanePosition:
    lane: Lane
    s: float
    distance: float


def nearest_lane(town: Town, x: float, y: float, heading: float | None = None) -> LanePosition:
    """The lane closest to (x, y); with `heading`, lanes pointing the other way are skipped."""
    best: LanePosition | None = None
    for lane, hl in zip(town.lanes, town.highway_lanes, strict=True):
        s, lat = hl.local_coordinates(np.array([x, y]))
        s_c = min(max(s, 0.0), lane.length)
        dist = abs(lat) + max(s - lane.length, 0.0) + max(-s, 0.0)
        if heading is not None and abs(wrap_angle(lane.piece.heading_at(s_c) - heading)) > 1.2:
            continue
        if best is None or dist < best.distance:
            best = LanePosition(lane, s_c, dist)
    if best is None:
        raise ValueError(f"no lane of town {town.name!r} near ({x:.1f}, {y:.1f})")
    return best


def plan_lanes(town: Town, start: LanePosition, goal: LanePosition) -> list[Lane]:
    """A* (Euclidean heuristic) from the start lane to the goal lane."""
    if start.lane.id == goal.lane.id and goal.s > start.s:
        return [start.lane]
    g = town.graph
    pos = town.point_positions

    def h(a: str, b: str) -> float:
        return math.dist(pos[a], pos[b])

    try:
        points = nx.astar_path(g, start.lane.end, goal.lane.start, heuristic=h, weight="weight")
    except nx.NetworkXNoPath:
        raise UnreachableGoal(f"town {town.name!r}: the goal on lane {goal.lane.id!r} cannot be "
                              f"reached from lane {start.lane.id!r}") from None
    lanes = [start.lane]
    lanes += [town.lane_by_id[g.edges[a, b]["lane"]] for a, b in itertools.pairwise(points)]
    lanes.append(goal.lane)
    return lanes


class Route:
    """The line a car follows from a start to a goal, with its ground truth per sample.

    Arrays (length n): `x`, `y`, `heading`, `curvature` (1/m, left positive), `s` (metres
    from the start), `maneuver` (codes of `Maneuver`), `lane_index` (into `lanes`),
    `junction_ahead_m` (distance to the start of the next junction connector, -1 if none)
    and `branch_code` (0 straight, 1 left, 2 right, -1 none) for that junction.
    """

    def __init__(self, town: Town, lanes: list[Lane], start_s: float, goal_s: float) -> None:
        self.town = town
        self.lanes = lanes
        self.start_s = start_s
        """Where the route starts along its first lane (m)."""
        xs, ys, hs, ks, ms, li = [], [], [], [], [], []
        for i, lane in enumerate(lanes):
            a = start_s if i == 0 else 0.0
            b = goal_s if i == len(lanes) - 1 else lane.length
            n = max(1, int(round((b - a) / SAMPLE_M)))
            # Drop each lane's last sample: it is the next lane's first.
            last = i == len(lanes) - 1
            for k in range(n + (1 if last else 0)):
                s = a + (b - a) * k / n
                px, py = lane.piece.point_at(s)
                xs.append(px)
                ys.append(py)
                hs.append(lane.piece.heading_at(s))
                ks.append(lane.piece.curvature)
                ms.append(lane.maneuver.code)
                li.append(i)
        self.x = np.array(xs)
        self.y = np.array(ys)
        self.heading = np.array(hs)
        self.curvature = np.array(ks)
        self.maneuver = np.array(ms, dtype=np.int8)
        self.lane_index = np.array(li, dtype=np.int32)
        seg = np.hypot(np.diff(self.x), np.diff(self.y))
        self.s = np.concatenate([[0.0], np.cumsum(seg)])
        self.length = float(self.s[-1])
        self._lists = (xs, ys, hs)
        self._wp_offsets: dict = {}
        self._junction_lookahead()
        self._curvature_lookahead()

    def _junction_lookahead(self) -> None:
        n = len(self.x)
        ahead = np.full(n, -1.0)
        branch = np.full(n, -1, dtype=np.int8)
        next_s, next_b = -1.0, -1
        codes = {Maneuver.GO_STRAIGHT: 0, Maneuver.TURN_LEFT_AT_JUNCTION: 1,
                 Maneuver.TURN_RIGHT_AT_JUNCTION: 2}
        is_junction = np.array([self.lanes[i].element in self.town.junction_by_id
                                for i in self.lane_index])
        for k in range(n - 1, -1, -1):
            if is_junction[k] and (k == 0 or not is_junction[k - 1]
                                   or self.lane_index[k - 1] != self.lane_index[k]):
                next_s = self.s[k]
                next_b = codes[self.lanes[self.lane_index[k]].maneuver]
            if next_s >= 0:
                ahead[k] = max(next_s - self.s[k], 0.0)
                branch[k] = next_b
            if is_junction[k]:
                ahead[k], branch[k] = 0.0, codes[self.lanes[self.lane_index[k]].maneuver]
        self.junction_ahead_m = ahead
        self.branch_code = branch
        self.in_junction = is_junction

    # ---- construction -------------------------------------------------------------------

    @classmethod
    def plan(cls, town: Town, start: tuple[float, float, float],
             goal: tuple[float, float]) -> Route:
        """A* from a start pose (x, y, heading) to the lane point nearest the goal (x, y)."""
        a = nearest_lane(town, *start)
        b = nearest_lane(town, *goal)
        return cls(town, plan_lanes(town, a, b), a.s, b.s)

    @classmethod
    def random(cls, town: Town, rng: np.random.Generator, min_m: float = 200.0,
               max_m: float = 2000.0, tries: int = 200) -> Route:
        """A route between random lane points, `min_m` to `max_m` long (seeded by `rng`)."""
        road_lanes = [ln for ln in town.lanes if ln.element in town.road_by_id]
        weights = np.array([ln.length for ln in road_lanes])
        weights /= weights.sum()
        for _ in range(tries):
            la, lb = rng.choice(len(road_lanes), size=2, p=weights)
            a, b = road_lanes[la], road_lanes[lb]
            sa = float(rng.uniform(0.0, a.length * 0.9))
            sb = float(rng.uniform(a.length * 0.0, b.length))
            start, goal = LanePosition(a, sa, 0.0), LanePosition(b, sb, 0.0)
            try:
                lanes = plan_lanes(town, start, goal)
            except UnreachableGoal:
                continue
            route = cls(town, lanes, sa, sb)
            if min_m <= route.length <= max_m:
                return route
        raise ValueError(f"town {town.name!r}: found no route between {min_m} and {max_m} m "
                         f"in {tries} tries")

    # ---- queries ------------------------------------------------------------------------

    def maneuver_at(self, i: int) -> Maneuver:
        return Maneuver.from_code(int(self.maneuver[i]))

    def element_at(self, i: int) -> str:
        return self.lanes[int(self.lane_index[i])].element

    def track(self, x: float, y: float, i: int) -> int:
        """Index of the sample nearest (x, y), searched locally from the previous index `i`."""
        xs, ys, _ = self._lists
        n = len(xs) - 1
        best = (xs[i] - x) ** 2 + (ys[i] - y) ** 2
        while i < n:
            d = (xs[i + 1] - x) ** 2 + (ys[i + 1] - y) ** 2
            if d > best:
                break
            best, i = d, i + 1
        while i > 0:
            d = (xs[i - 1] - x) ** 2 + (ys[i - 1] - y) ** 2
            if d >= best:
                break
            best, i = d, i - 1
        return i

    def frenet(self, x: float, y: float, yaw: float, i: int) -> tuple[float, float]:
        """(d, phi) at sample i: signed lateral offset (m, left positive) and heading error."""
        xs, ys, hs = self._lists
        h = hs[i]
        d = -math.sin(h) * (x - xs[i]) + math.cos(h) * (y - ys[i])
        return d, wrap_angle(yaw - h)

    def waypoint_indices(self, i: int, n: int, spacing_m: float) -> np.ndarray:
        key = (n, spacing_m)
        offsets = self._wp_offsets.get(key)
        if offsets is None:
            offsets = round(spacing_m / SAMPLE_M) * np.arange(1, n + 1)
            self._wp_offsets[key] = offsets
        return np.minimum(i + offsets, len(self.x) - 1)

    def curvature_ahead(self, i: int) -> float:
        """Mean signed curvature (1/m) over the next `CURVATURE_HORIZON_M` metres."""
        return self._curv_ahead[i]

    def _curvature_lookahead(self) -> None:
        n = len(self.x)
        w = int(CURVATURE_HORIZON_M / SAMPLE_M)
        csum = np.concatenate([[0.0], np.cumsum(self.curvature)])
        j = np.minimum(np.arange(n) + w, n - 1)
        self._curv_ahead = ((csum[j + 1] - csum[:n]) / (j + 1 - np.arange(n))).tolist()
