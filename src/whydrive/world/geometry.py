"""Plane geometry of road pieces: straight segments and circular arcs.

The world uses right-handed, y-up metric coordinates: x east, y north, headings in
radians counter-clockwise from +x. highway-env's lanes use the same arithmetic (it only
*draws* with y down), so a counter-clockwise arc here is a `CircularLane` whose phase
increases, which highway-env calls ``clockwise=True``. Lateral offsets are positive to the
left of the direction of travel, as in highway-env.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from highway_env.road.lane import AbstractLane, CircularLane, LineType, StraightLane

Point = tuple[float, float]


def wrap_angle(a: float) -> float:
    """Wrap an angle to [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@dataclass(frozen=True)
class Straight:
    """A straight piece from `start` to `end` (metres)."""

    start: Point
    end: Point
    kind: str = "straight"

    @property
    def length(self) -> float:
        return math.hypot(self.end[0] - self.start[0], self.end[1] - self.start[1])

    @property
    def curvature(self) -> float:
        return 0.0

    def heading_at(self, s: float) -> float:
        return math.atan2(self.end[1] - self.start[1], self.end[0] - self.start[0])

    def point_at(self, s: float, lateral: float = 0.0) -> Point:
        h = self.heading_at(0.0)
        c, sn = math.cos(h), math.sin(h)
        return (self.start[0] + s * c - lateral * sn, self.start[1] + s * sn + lateral * c)

    def offset(self, lateral: float) -> Straight:
        """The parallel piece `lateral` metres to the left."""
        return Straight(self.point_at(0.0, lateral), self.point_at(self.length, lateral))

    def reversed(self) -> Straight:
        return Straight(self.end, self.start)

    def to_dict(self) -> dict:
        return {"kind": "straight", "start": list(self.start), "end": list(self.end)}


@dataclass(frozen=True)
class Arc:
    """A circular arc. It runs counter-clockwise (bends left) when end_phase > start_phase."""

    center: Point
    radius: float
    start_phase: float
    end_phase: float
    kind: str = "arc"

    @property
    def ccw(self) -> bool:
        return self.end_phase > self.start_phase

    @property
    def length(self) -> float:
        return self.radius * abs(self.end_phase - self.start_phase)

    @property
    def curvature(self) -> float:
        """Signed curvature (1/m), positive when the arc bends left."""
        return (1.0 if self.ccw else -1.0) / self.radius

    def _phase(self, s: float) -> float:
        return self.start_phase + (s / self.radius) * (1.0 if self.ccw else -1.0)

    def heading_at(self, s: float) -> float:
        return wrap_angle(self._phase(s) + (math.pi / 2 if self.ccw else -math.pi / 2))

    def point_at(self, s: float, lateral: float = 0.0) -> Point:
        # Left of a counter-clockwise arc is towards its centre.
        r = self.radius - lateral if self.ccw else self.radius + lateral
        p = self._phase(s)
        return (self.center[0] + r * math.cos(p), self.center[1] + r * math.sin(p))

    def offset(self, lateral: float) -> Arc:
        r = self.radius - lateral if self.ccw else self.radius + lateral
        if r <= 0:
            raise ValueError(f"offset {lateral} m collapses an arc of radius {self.radius} m")
        return Arc(self.center, r, self.start_phase, self.end_phase)

    def reversed(self) -> Arc:
        return Arc(self.center, self.radius, self.end_phase, self.start_phase)

    def to_dict(self) -> dict:
        return {
            "kind": "arc",
            "center": list(self.center),
            "radius": self.radius,
            "start_phase": self.start_phase,
            "end_phase": self.end_phase,
        }


Piece = Straight | Arc


def piece_from_dict(d: dict, where: str) -> Piece:
    """Build a piece from its JSON form; `where` names it in error messages."""
    kind = require(d, "kind", where)
    if kind == "straight":
        return Straight(_point(require(d, "start", where), where),
                        _point(require(d, "end", where), where))
    if kind == "arc":
        return Arc(
            _point(require(d, "center", where), where),
            float(require(d, "radius", where)),
            float(require(d, "start_phase", where)),
            float(require(d, "end_phase", where)),
        )
    raise ValueError(f"{where}: field 'kind' is {kind!r}, expected 'straight' or 'arc'")


def require(d: dict, key: str, where: str):
    if not isinstance(d, dict) or key not in d:
        raise ValueError(f"{where} is missing field {key!r}")
    return d[key]


def _point(v, where: str) -> Point:
    if not (isinstance(v, list | tuple) and len(v) == 2):
        raise ValueError(f"{where}: expected a point [x, y], got {v!r}")
    return (float(v[0]), float(v[1]))


def sample_piece(piece: Piece, step: float, lateral: float = 0.0) -> np.ndarray:
    """Points every `step` metres along a piece, both ends included, shape (n, 2)."""
    n = max(2, int(math.ceil(piece.length / step)) + 1)
    return np.array([piece.point_at(s, lateral) for s in np.linspace(0.0, piece.length, n)])


def to_highway_lane(piece: Piece, width: float, speed_limit: float) -> AbstractLane:
    """The highway-env lane with this piece as its centre line."""
    lines = (LineType.CONTINUOUS, LineType.STRIPED)
    if isinstance(piece, Straight):
        return StraightLane(piece.start, piece.end, width=width, line_types=lines,
                            speed_limit=speed_limit)
    return CircularLane(
        piece.center, piece.radius, piece.start_phase, piece.end_phase,
        clockwise=piece.ccw,  # highway-env names phase-increasing arcs "clockwise" (y-down)
        width=width, line_types=lines, speed_limit=speed_limit,
    )
