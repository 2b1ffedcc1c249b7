"""Props along the curbs, placed by seed: buildings, trees, poles, fences, and traffic
lights and speed signs at junction approaches.

Every prop keeps clear of every lane (the junction connectors included), so the road
surface is always free, and no two props overlap. Footprints are oriented rectangles; the
env collides the car against them.
"""

from __future__ import annotations

import math
import random
from collections import defaultdict

import numpy as np

from whydrive.world.geometry import Arc, Straight, sample_piece
from whydrive.world.town import Junction, Lane, Prop, Road, obb_distance

_CELL_M = 20.0


class _Occupancy:
    """Spatial hash of lane samples and placed props, to keep props apart and off the road."""

    def __init__(self, lanes: list[Lane], lane_width: float) -> None:
        pts = np.concatenate([sample_piece(ln.piece, 1.0) for ln in lanes])
        self.lane_pts: dict[tuple[int, int], np.ndarray] = {}
        keys = np.floor(pts / _CELL_M).astype(int)
        buckets: dict[tuple[int, int], list] = defaultdict(list)
        for k, p in zip(map(tuple, keys), pts, strict=True):
            buckets[k].append(p)
        self.lane_pts = {k: np.array(v) for k, v in buckets.items()}
        self.props: dict[tuple[int, int], list[Prop]] = defaultdict(list)
        self.half_lane = lane_width / 2

    def _near(self, x: float, y: float, r: float):
        kx, ky = int(math.floor(x / _CELL_M)), int(math.floor(y / _CELL_M))
        n = int(math.ceil(r / _CELL_M))
        for i in range(kx - n, kx + n + 1):
            for j in range(ky - n, ky + n + 1):
                yield (i, j)

    def fits(self, p: Prop, road_clearance: float) -> bool:
        """Whether `p` keeps `road_clearance` metres off every lane edge and overlaps no prop."""
        reach = math.hypot(p.length, p.width) / 2
        for key in self._near(p.x, p.y, reach + self.half_lane + road_clearance):
            pts = self.lane_pts.get(key)
            if pts is not None and obb_distance(pts[:, 0], pts[:, 1], p).min() < (
                    self.half_lane + road_clearance):
                return False
        for key in self._near(p.x, p.y, reach + 20.0):
            for q in self.props.get(key, ()):
                if _obb_overlap(p, q):
                    return False
        return True

    def add(self, p: Prop) -> None:
        self.props[(int(math.floor(p.x / _CELL_M)), int(math.floor(p.y / _CELL_M)))].append(p)


def _corners(p: Prop) -> np.ndarray:
    c, s = math.cos(p.yaw), math.sin(p.yaw)
    hl, hw = p.length / 2 + 0.3, p.width / 2 + 0.3  # keep a small gap between props
    return np.array([[p.x + c * a - s * b, p.y + s * a + c * b]
                     for a, b in ((hl, hw), (hl, -hw), (-hl, -hw), (-hl, hw))])


def _obb_overlap(p: Prop, q: Prop) -> bool:
    """Separating-axis test of two footprints."""
    if math.hypot(p.x - q.x, p.y - q.y) > (math.hypot(p.length, p.width)
                                           + math.hypot(q.length, q.width)) / 2 + 1.0:
        return False
    cp, cq = _corners(p), _corners(q)
    for yaw in (p.yaw, p.yaw + math.pi / 2, q.yaw, q.yaw + math.pi / 2):
        axis = np.array([math.cos(yaw), math.sin(yaw)])
        a, b = cp @ axis, cq @ axis
        if a.max() < b.min() or b.max() < a.min():
            return False
    return True


def place_props(roads: list[Road], junctions: tuple[Junction, ...], lanes: list[Lane],
                lane_width: float, sidewalk_width: float, seed: int,
                density: float = 1.0) -> tuple[Prop, ...]:
    """Props along both curbs of every road and at every junction approach, by `seed`."""
    rng = random.Random(seed * 7919 + 17)
    occ = _Occupancy(lanes, lane_width)
    curb = lane_width  # road centre line to curb
    props: list[Prop] = []

    def put(p: Prop, clearance: float) -> bool:
        if occ.fits(p, clearance):
            occ.add(p)
            props.append(p)
            return True
        return False

    # Junction furniture first, so the street props fill in around it.
    for j in junctions:
        for a in j.arms:
            d = (-a.direction[0], -a.direction[1])  # travel direction towards the junction
            right = (d[1], -d[0])
            base = (j.center[0] + (j.half_size + 2.5) * a.direction[0],
                    j.center[1] + (j.half_size + 2.5) * a.direction[1])
            off = curb + 0.8
            yaw = math.atan2(d[1], d[0])
            put(Prop("traffic_light", base[0] + off * right[0], base[1] + off * right[1], yaw,
                     0.4, 0.4, 4.5), 0.3)
            sign_at = (base[0] + 6.0 * a.direction[0] + off * right[0],
                       base[1] + 6.0 * a.direction[1] + off * right[1])
            if rng.random() < 0.6:
                put(Prop("speed_sign", sign_at[0], sign_at[1], yaw, 0.3, 0.3, 2.6), 0.3)

    for r in roads:
        for piece in r.pieces:
            for side in (1.0, -1.0):  # left and right of the road's forward direction
                if isinstance(piece, Straight):
                    _street_side(piece, side, curb, sidewalk_width, rng, density, put)
                elif isinstance(piece, Arc):
                    _curve_side(piece, side, curb, sidewalk_width, rng, density, put)
    return tuple(props)


def _street_side(piece: Straight, side: float, curb: float, sidewalk: float,
                 rng: random.Random, density: float, put) -> None:
    h = piece.heading_at(0.0)
    s = rng.uniform(2.0, 8.0)
    lamp_next = rng.uniform(5.0, 25.0)
    while s < piece.length - 2.0:
        roll = rng.random()
        if s >= lamp_next:
            x, y = piece.point_at(s, side * (curb + sidewalk - 0.4))
            put(Prop("pole", x, y, h, 0.25, 0.25, rng.uniform(5.0, 7.0)), 0.3)
            lamp_next = s + rng.uniform(22.0, 35.0)
        if roll < 0.45 * density:
            length, depth = rng.uniform(8.0, 18.0), rng.uniform(7.0, 14.0)
            setback = rng.uniform(2.5, 8.0)
            x, y = piece.point_at(s + length / 2, side * (curb + sidewalk + setback + depth / 2))
            if s + length < piece.length:
                put(Prop("building", x, y, h, length, depth, rng.uniform(5.0, 22.0)),
                    sidewalk + 1.0)
            s += length + rng.uniform(1.0, 6.0)
        elif roll < 0.75 * density:
            x, y = piece.point_at(s, side * (curb + sidewalk + rng.uniform(0.8, 2.5)))
            put(Prop("tree", x, y, rng.uniform(-math.pi, math.pi), 0.6, 0.6,
                     rng.uniform(4.0, 9.0)), sidewalk)
            s += rng.uniform(4.0, 9.0)
        elif roll < 0.87 * density:
            length = rng.uniform(6.0, 16.0)
            if s + length < piece.length:
                x, y = piece.point_at(s + length / 2, side * (curb + sidewalk + 0.4))
                put(Prop("fence", x, y, h, length, 0.15, rng.uniform(0.9, 1.6)), sidewalk)
            s += length + rng.uniform(1.0, 4.0)
        else:
            s += rng.uniform(3.0, 10.0)


def _curve_side(piece: Arc, side: float, curb: float, sidewalk: float,
                rng: random.Random, density: float, put) -> None:
    """Trees and lamps follow a curve; the inside of a tight curve stays open."""
    s = rng.uniform(1.0, 5.0)
    while s < piece.length:
        if rng.random() < 0.6 * density:
            x, y = piece.point_at(s, side * (curb + sidewalk + rng.uniform(0.8, 2.0)))
            put(Prop("tree", x, y, rng.uniform(-math.pi, math.pi), 0.6, 0.6,
                     rng.uniform(4.0, 9.0)), sidewalk)
        elif rng.random() < 0.3:
            x, y = piece.point_at(s, side * (curb + sidewalk - 0.4))
            put(Prop("pole", x, y, piece.heading_at(s), 0.25, 0.25, 6.0), 0.3)
        s += rng.uniform(6.0, 12.0)
