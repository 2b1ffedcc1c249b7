"""What the car does along the road, and why: longitudinal actions and causes by intervention.

Longitudinal action (`LongitudinalLabeller`), per tick, from the speed alone:
  stopped        below `STOPPED_MPS`;
  starting       moving off from a halt: up to `STARTING_S` after it, while below
                 `STARTING_MPS` and not braking;
  stopping       braking to a halt: decelerating, and at this deceleration the car stands
                 within `STOPPING_S`;
  slowing_down   decelerating, but not to a halt soon;
  speeding_up    accelerating;
  keeping_speed  neither.
The acceleration is the speed's rate of change smoothed over `SMOOTH_S`; "decelerating" and
"accelerating" switch on beyond `ACCEL_ON_MPS2` and off below `ACCEL_OFF_MPS2`, so that the
label does not flicker when the car holds its speed with small corrections.

Causes (`causes_of`), the definition of a risk object in the paper's related work (remove
the pedestrian and "stop" turns into "go") applied to the driver's own policy: the policy is
asked again with each hazard taken out of its observation:
  lead_car    the lead car's features absent;
  red_light   the ego's light green (it was red or yellow);
  pedestrian  no pedestrian in or entering the path (standing and walking groups);
  parked_car  the parked car's features absent;
  curve       the waypoints ahead straightened (a straight line along the first one).
A hazard is a cause when its removal moves the longitudinal command (throttle, -1 full brake
to +1 full throttle) by more than `CAUSE_MARGIN` towards going; the primary cause is the one
whose removal moves it most, and `none` when no removal does (a slow start, say). Each
hazard's effect (command with it removed minus the command as driven) is kept.

Near a red stop line (within `AT_LINE_M`) the light is the cause even where another
hazard's removal moves the command more: a car that stopped 2 m short of the line for
someone on the crossing beyond it would, without them, roll up to the line and wait there
for the light. Counting that roll as going named the pedestrian, not the light, in 573 of
the 973 pedestrian frames of the expert's 20 town02 drives (59%), each with the car
standing 2 m short of its red line, and so disagreed with the obvious reading
(`benchmarks/cause_agreement.py`: the nearest of light and pedestrian).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from whydrive.config import EnvConfig
from whydrive.env.hazards import HAZARD_ABSENT, LIGHT_RANGE_M, N_HAZARD

LONGITUDINAL_ACTIONS = ("stopped", "stopping", "slowing_down", "keeping_speed", "speeding_up",
                        "starting")
EXPLAINED_ACTIONS = frozenset({"stopped", "stopping", "slowing_down", "starting"})
"""The actions whose cause is asked for: the car is not simply going."""
HAZARDS = ("red_light", "lead_car", "pedestrian", "parked_car", "curve")
CAUSES = (*HAZARDS, "none")

STOPPED_MPS = 0.1
STARTING_MPS = 3.0
STARTING_S = 3.0
STOPPING_S = 3.0
SMOOTH_S = 0.3
ACCEL_ON_MPS2 = 0.4
ACCEL_OFF_MPS2 = 0.2
CAUSE_MARGIN = 0.3
"""A removal must move the throttle command (-1..1) this much towards going to count."""
CAUSES_VERSION = 2
"""The causes' definition, recorded in traffic drive logs (`causes_version`): 2 adds the
red stop line rule (`AT_LINE_M`); logs without the field follow version 1."""
AT_LINE_M = 4.0
"""A car this near its red (or yellow) stop line waits for the light: removing anything
else lets it roll up to the line at most, which is no going (`causes_of`)."""
CURVE_KAPPA = 1.0 / 200.0
"""Waypoints bending tighter than a 200 m radius somewhere ahead: there is a curve to remove."""


class LongitudinalLabeller:
    """Labels each tick of an episode with its longitudinal action (module docstring). Call
    `reset` at an episode's start, then `update(speed)` once per physics tick."""

    def __init__(self, dt_s: float = 1.0 / 30.0) -> None:
        self.dt = dt_s
        self.reset()

    def reset(self) -> None:
        self._v: float | None = None
        self._a = 0.0
        self._sign = 0  # -1 decelerating, +1 accelerating, 0 neither (with hysteresis)
        self._since_stop = math.inf

    def update(self, speed_mps: float) -> str:
        v = float(speed_mps)
        if self._v is not None:
            alpha = self.dt / (SMOOTH_S + self.dt)
            self._a += alpha * ((v - self._v) / self.dt - self._a)
        self._v = v
        a = self._a
        if self._sign == 0:
            if a <= -ACCEL_ON_MPS2:
                self._sign = -1
            elif a >= ACCEL_ON_MPS2:
                self._sign = 1
        elif (self._sign < 0 and a > -ACCEL_OFF_MPS2) or (self._sign > 0 and a < ACCEL_OFF_MPS2):
            self._sign = 0
        if v < STOPPED_MPS:
            self._since_stop = 0.0
            return "stopped"
        self._since_stop += self.dt
        if self._since_stop <= STARTING_S and v < STARTING_MPS and self._sign >= 0:
            return "starting"
        if self._sign < 0:
            return "stopping" if v <= -a * STOPPING_S else "slowing_down"
        return "speeding_up" if self._sign > 0 else "keeping_speed"


def state_size(config: EnvConfig) -> int:
    """The paper's state at the head of the observation (speed, lateral offset, heading error
    and the waypoints); traffic's hazard values follow it."""
    return 3 + 2 * config.n_waypoints


def _curvature(wp: np.ndarray) -> float:
    """The largest |curvature| (1/m) of the circle through the car and consecutive waypoints."""
    pts = np.vstack([[0.0, 0.0], wp])
    a, b, c = pts[:-2], pts[1:-1], pts[2:]
    ab, bc, ca = b - a, c - b, a - c
    cross = np.abs(ab[:, 0] * bc[:, 1] - ab[:, 1] * bc[:, 0])
    norms = np.linalg.norm(ab, axis=1) * np.linalg.norm(bc, axis=1) * np.linalg.norm(ca, axis=1)
    kappa = np.where(norms > 1e-9, 2.0 * cross / np.maximum(norms, 1e-9), 0.0)
    return float(kappa.max()) if len(kappa) else 0.0


def present_hazards(obs: np.ndarray, config: EnvConfig) -> tuple[str, ...]:
    """The hazards of `HAZARDS` the observation shows (a light only while red or yellow)."""
    m = state_size(config)
    out = []
    if len(obs) >= m + N_HAZARD:
        hz = obs[m:m + N_HAZARD]
        if hz[3] > 0.5 and (hz[6] > 0.5 or hz[7] > 0.5):
            out.append("red_light")
        if hz[0] > 0.5:
            out.append("lead_car")
        if hz[8] > 0.5 or hz[16] > 0.5:
            out.append("pedestrian")
        if hz[12] > 0.5:
            out.append("parked_car")
    if _curvature(np.asarray(obs[3:m], dtype=np.float64).reshape(-1, 2)) > CURVE_KAPPA:
        out.append("curve")
    return tuple(out)


def remove_hazard(obs: np.ndarray, hazard: str, config: EnvConfig) -> np.ndarray:
    """A copy of `obs` with `hazard` (one of HAZARDS) taken out, as the module says."""
    if hazard not in HAZARDS:
        raise ValueError(f"hazard is {hazard!r}, expected one of {', '.join(HAZARDS)}")
    out = np.array(obs, dtype=np.float32, copy=True)
    m = state_size(config)
    if hazard == "curve":
        wp = out[3:m].reshape(-1, 2)
        first = wp[0].astype(np.float64)
        norm = math.hypot(*first)
        u = first / norm if norm > 1e-6 else np.array([1.0, 0.0])
        k = np.arange(1, len(wp) + 1)[:, None] * config.waypoint_spacing_m
        wp[:] = k * u
        return out
    if len(out) < m + N_HAZARD:
        return out  # no traffic, nothing of it to remove
    hz = out[m:m + N_HAZARD]
    groups = {"lead_car": (slice(0, 3),), "pedestrian": (slice(8, 12), slice(16, 20)),
              "parked_car": (slice(12, 15),)}
    if hazard == "red_light":
        if hz[3] > 0.5:
            hz[5:8] = (1.0, 0.0, 0.0)
        return out
    for sl in groups[hazard]:
        hz[sl] = HAZARD_ABSENT[sl]
    return out


@dataclass(frozen=True)
class Causes:
    """Why the car does what it does at one tick: `cause` (one of CAUSES); per hazard the
    change of the throttle command when it alone is removed (`effects`, 0.0 for a hazard not
    present); `throttle`, the command as driven; `joint`: True when the cause holds the car
    together with another hazard: no single removal mattered but removing every present
    hazard did (the cause is then the one that alone holds the car back most), or the car
    waits at a red stop line, where another hazard's removal would only let it roll up to
    the line (the cause is then the light)."""

    cause: str
    effects: dict[str, float]
    throttle: float
    joint: bool = False


Probe = Callable[[np.ndarray], np.ndarray]
"""obs -> action, without changing the driver's state (`probe_for`)."""


def _stop_line_m(obs: np.ndarray, config: EnvConfig) -> float:
    """The front bumper's distance to the next stop line (m), as the observation has it."""
    return float(obs[state_size(config) + 4]) * LIGHT_RANGE_M


def _without(obs: np.ndarray, hazards, config: EnvConfig) -> np.ndarray:
    for h in hazards:
        obs = remove_hazard(obs, h, config)
    return obs


def causes_of(probe: Probe, obs: np.ndarray, config: EnvConfig,
              margin: float = CAUSE_MARGIN) -> Causes:
    """Ask the driver (`probe`) again with each present hazard removed.

    Two hazards may each be enough to hold the car (waiting at a red light while someone
    crosses beyond the stop line): removing either alone changes nothing. Then every present
    hazard is removed together, and if that lets the car go, the cause is the hazard that,
    left alone in the scene, holds the car back most (`joint`)."""
    def throttle(o: np.ndarray) -> float:
        return float(probe(o)[1])

    base = throttle(obs)
    present = present_hazards(obs, config)
    effects = dict.fromkeys(HAZARDS, 0.0)
    for h in present:
        effects[h] = round(throttle(remove_hazard(obs, h, config)) - base, 4)
    best = max(HAZARDS, key=lambda h: effects[h])
    if effects[best] > margin:
        if best != "red_light" and "red_light" in present and \
                _stop_line_m(obs, config) <= AT_LINE_M:
            return Causes("red_light", effects, base, joint=True)
        return Causes(best, effects, base)
    if len(present) > 1:
        free = throttle(_without(obs, present, config))
        if free - base > margin:
            held = {h: free - throttle(_without(obs, [o for o in present if o != h], config))
                    for h in present}
            top = max(present, key=lambda h: held[h])
            if held[top] > margin:
                return Causes(top, effects, base, joint=True)
    return Causes("none", effects, base)


def probe_for(policy: Callable) -> Probe:
    """A stateless probe of a driver's policy: the expert's `act` on a copy of its state
    (its yellow decision, integral and rounding memory), the agent's actor without the
    holding of actions between decisions. Any other callable is taken to be stateless."""
    from whydrive.agent.expert import ExpertDriver
    from whydrive.agent.policy import AgentDriver

    owner = getattr(policy, "__self__", None)
    if isinstance(owner, ExpertDriver):
        return lambda obs: copy.copy(owner).act(obs)
    if isinstance(owner, AgentDriver):
        return owner.action
    probe = getattr(policy, "probe", None)
    return probe if callable(probe) else policy


def cause_actor(cause: str, info: dict) -> int:
    """The id of what the cause names, from the env's `info`: an actor's row in `Actors`
    (lead car, pedestrian, parked car), the light's index in `Traffic.lights()` for a red
    light; -1 for curve and none (or without traffic)."""
    if cause == "lead_car" and info.get("lead_car"):
        return int(info["lead_car"]["id"])
    if cause == "pedestrian":
        near = [p for p in (info.get("pedestrian"), info.get("walker")) if p]
        if near:
            return int(min(near, key=lambda p: p["distance_m"])["id"])
    if cause == "parked_car" and info.get("parked_car"):
        return int(info["parked_car"]["id"])
    if cause == "red_light":
        return int(info.get("light_id", -1))
    return -1
