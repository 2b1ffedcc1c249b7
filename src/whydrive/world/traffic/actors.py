"""What the traffic is at one tick, as everything outside the simulation reads it: the
actors' kinds, bodies and colours, and `Actors`, every actor's row (`Traffic.actors()`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

ACTOR_KINDS = ("car", "parked_car", "pedestrian")
CAR, PARKED_CAR, PEDESTRIAN = 0, 1, 2

ACTOR_DTYPE = np.dtype([
    ("id", np.int32), ("kind", np.int8), ("active", np.bool_),
    ("x", np.float64), ("y", np.float64), ("yaw", np.float64), ("speed", np.float64),
    ("length", np.float64), ("width", np.float64), ("colour", np.int8)])
"""`Actors.records()` as one structured array (see `Actors` for the fields)."""

N_COLOURS = 8

CAR_BODIES = ((4.2, 1.75), (4.5, 1.8), (4.8, 1.85), (5.1, 1.95))
"""(length, width) of the other cars' bodies, moving or parked (m)."""

EGO_LENGTH_M, EGO_WIDTH_M = 5.0, 2.0  # highway-env's Vehicle
PEDESTRIAN_LENGTH_M, PEDESTRIAN_WIDTH_M = 0.3, 0.5


@dataclass(frozen=True, eq=False)
class Actors:
    """Every actor at one tick, one row per actor in a layout fixed for the Traffic's life:
    `id` (the row), `kind` (index into ACTOR_KINDS), `active` (False while a car waits to
    enter the road), centre `x`, `y` (m), `yaw` (rad, CCW from +x), `speed` (m/s), footprint
    `length` and `width` (m), `colour` (0..N_COLOURS-1). Arrays are read-only."""

    id: np.ndarray
    kind: np.ndarray
    active: np.ndarray
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray
    length: np.ndarray
    width: np.ndarray
    colour: np.ndarray

    def __len__(self) -> int:
        return len(self.id)

    def records(self) -> np.ndarray:
        """The same rows as one structured array of ACTOR_DTYPE."""
        out = np.zeros(len(self), dtype=ACTOR_DTYPE)
        for name in ACTOR_DTYPE.names:
            out[name] = getattr(self, name)
        return out

    def mask(self, kind: str) -> np.ndarray:
        """Rows of one kind: 'car', 'parked_car' or 'pedestrian'."""
        if kind not in ACTOR_KINDS:
            raise ValueError(f"actor kind {kind!r}: expected one of {', '.join(ACTOR_KINDS)}")
        return self.kind == ACTOR_KINDS.index(kind)
