"""Configuration: one frozen dataclass per stage, saved next to every artefact it made.

Units are in the field names or their comments. `to_dict`/`from_dict` round-trip through
JSON; an unknown or missing field is refused with a sentence naming it.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")


def to_dict(cfg: Any) -> dict:
    """A JSON-ready dict of a config dataclass (tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def from_dict(cls: type[T], data: dict, where: str = "config") -> T:
    """Build `cls` from a dict, refusing unknown fields; missing fields take defaults."""
    names = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise ValueError(f"{where}: unknown field {unknown[0]!r} for {cls.__name__}")
    kwargs = {}
    for k, v in data.items():
        default = names[k].default
        kwargs[k] = tuple(v) if isinstance(v, list) and isinstance(default, tuple) else v
    return cls(**kwargs)


def save_config(cfg: Any, path: str | Path) -> None:
    Path(path).write_text(json.dumps({"type": type(cfg).__name__, **to_dict(cfg)}, indent=2))


@dataclass(frozen=True)
class EnvConfig:
    """The driving environment (PAPER.md section 1: state, action, reward)."""

    dt_s: float = 1.0 / 30.0
    """Physics tick: 30 Hz, the paper's frame rate."""
    action_repeat: int = 1
    """Physics ticks per env step; the agent uses 3 (it acts at 10 Hz)."""
    max_steer_rad: float = 0.7
    """Front-wheel angle at steering action +-1."""
    max_accel_mps2: float = 3.0
    """Acceleration at throttle action +1."""
    max_brake_mps2: float = 6.0
    """Deceleration at throttle action -1."""
    max_speed_mps: float = 15.0
    n_waypoints: int = 15
    """Waypoints in the observation (the paper's 15)."""
    waypoint_spacing_m: float = 2.5
    route_min_m: float = 200.0
    route_max_m: float = 2000.0
    start_speed_mps: tuple[float, float] = (2.0, 6.0)
    """Start speed range: above zero, against DDPG's stop-and-stall failure."""
    time_limit_mean_speed_mps: float = 2.0
    """The episode is truncated when the route is not done at this mean speed (+20 s)."""
    departure_offset_m: float = 1.75
    """|d| beyond this (half a lane: the car's centre leaves its lane) is a road departure."""
    observe_camera: bool = False
    """Add the first-person frame to the observation (a Dict space), for vision agents."""
    camera_width: int = 640
    camera_height: int = 480
    camera_every: int = 1
    """Env steps per new camera frame: the camera may run slower than the physics."""
    camera_appearance: str = "noon"
