"""Configuration: one frozen dataclass per stage, saved next to every artefact it made.

Units are in the field names or their comments. `to_dict`/`from_dict` round-trip through
JSON; an unknown or missing field is refused with a sentence naming it.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

if TYPE_CHECKING:
    from whydrive.world.traffic.config import TrafficConfig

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
    traffic: str | TrafficConfig = "none"
    """Traffic in the town: a preset name ("none", "light", "busy") or a
    `whydrive.world.traffic.config.TrafficConfig`. "none" is today's static town, bit for bit;
    anything else adds the hazard features to the observation (`whydrive.env.hazards`) and
    the rules below."""
    traffic_backend: str = "auto"
    """How SUMO runs: "libsumo" (in process, fastest, one simulation per process), "traci"
    (a SUMO subprocess, any number) or "auto" (libsumo while no other simulation holds it)."""
    speed_limit_kmh: float = 30.0
    """In traffic: the town's speed limit, which every speed sign shows."""
    speeding_penalty: float = 2.0
    """In traffic: reward taken per physics tick and m/s over the speed limit. Above 1 so that
    speeding pays less than keeping the limit (the paper's reward earns |v| per tick: a
    penalty of 1 would leave it flat above the limit)."""
    red_light_penalty: float = 100.0
    """In traffic: reward taken once for each stop line crossed on red (the episode goes on,
    unless `red_light_ends_episode`)."""
    red_light_ends_episode: bool = False
    """In traffic: crossing a stop line on red ends the episode with the collision's -200
    instead (outcome "red_light"). The agent trains so: a -100 once is less than the reward
    of not waiting (some 8 per tick for 20 s), and it would learn to run the lights."""
    tyre_lateral_accel_mps2: float = 6.0
    """In traffic: the tyres hold no more lateral acceleration than this; steering beyond it
    is cut to it (the car runs wide), so an 8.25 m junction turn tops out near 7 m/s."""
    light_wait_s: float = 60.0
    """In traffic: time-limit allowance for each signalised stop line on the route (a light
    cycle is about 50 s)."""

    def __post_init__(self) -> None:
        if isinstance(self.traffic, dict):
            # A config read back from JSON: the TrafficConfig's fields.
            from whydrive.world.traffic.config import TrafficConfig

            object.__setattr__(self, "traffic", from_dict(TrafficConfig, self.traffic,
                                                          where="EnvConfig.traffic"))
        elif isinstance(self.traffic, str):
            if self.traffic != "none":
                from whydrive.world.traffic.config import TrafficConfig

                try:
                    TrafficConfig.preset(self.traffic)
                except ValueError:
                    raise ValueError(f"EnvConfig.traffic is {self.traffic!r}, expected a preset "
                                     f"name (none, light, busy) or a TrafficConfig") from None
        elif not _is_traffic_config(self.traffic):
            raise ValueError(f"EnvConfig.traffic is {self.traffic!r}, expected a preset name "
                             f"(none, light, busy) or a TrafficConfig")
        if self.traffic_backend not in ("auto", "libsumo", "traci"):
            raise ValueError(f"EnvConfig.traffic_backend is {self.traffic_backend!r}, expected "
                             f"'auto', 'libsumo' or 'traci'")

    @property
    def traffic_config(self) -> TrafficConfig:
        """`traffic` as a TrafficConfig (preset names resolved)."""
        from whydrive.world.traffic.config import TrafficConfig

        if isinstance(self.traffic, str):
            return TrafficConfig.preset(self.traffic)
        return self.traffic

    @property
    def has_traffic(self) -> bool:
        """Whether anything moves or signals: the hazard features and rules apply."""
        if isinstance(self.traffic, str):
            return self.traffic != "none"
        return not self.traffic.is_none


def _is_traffic_config(value: Any) -> bool:
    from whydrive.world.traffic.config import TrafficConfig

    return isinstance(value, TrafficConfig)
