"""A safety shield for the learned driver: automatic emergency braking on what it observes.

The DDPG actor brakes for what is ahead as it learned to, and on town02's 100 routes that
was not always enough: once it braked at -0.3 for a red light 43 m on while a pedestrian
walked into the lane 5 m ahead, and hit them at 2.3 m/s, where full braking stops in about
2 m (README, the traffic agent's failures). Production stacks put a rule-based check
behind a learned planner for exactly this (automatic emergency braking; a "shield" in safe
reinforcement learning, Alshiekh et al., AAAI 2018), so whydrive does too, on the agent's
own observation:

- for each hazard group it shows (lead car, standing pedestrian, walking pedestrian; not
  parked cars, `SHIELD_HAZARDS` says why) the shield asks whether the car's body will meet
  it on the path, and if so
  what constant deceleration stops the car `standoff_m` short of it (against a lead car,
  the closing speed's);
- where that deceleration is more than `trigger_mps2` and more than the actor's command
  gives, the throttle command becomes the brake that gives it with `headroom` to spare
  (full braking at most, and never less than the actor's own brake); steering is left as
  the actor chose it;
- standing still with someone or something within `standoff_m` ahead, the car is held.

A walking pedestrian meets the car when the time they are inside the car's swept width
overlaps the time the car takes to pass their line, each widened by `conflict_s`; one
standing in the path always does. The walker's offset reads at most 5 m in the observation
(its scale) while walkers up to 8.5 m off the path are reported, so a far one is taken to
be nearer than they are: the shield then brakes early, never late.

Because the shield reads the observation alone, the causes by intervention
(`agent.causes.causes_of`) see it as part of the driver: removing the pedestrian removes
the shield's reason to brake as well.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from whydrive.agent.causes import state_size
from whydrive.config import EnvConfig, from_dict, to_dict
from whydrive.env.hazards import (
    EGO_HALF_LENGTH_M,
    EGO_HALF_WIDTH_M,
    LEAD_RANGE_M,
    N_HAZARD,
    PED_LATERAL_SCALE_M,
    PED_RANGE_M,
    PED_SPEED_SCALE_MPS,
    PEDESTRIAN_HALF_M,
    SPEED_SCALE_MPS,
)

SHIELD_HAZARDS = ("lead_car", "pedestrian", "walker")
"""What the shield brakes for. Not parked cars: the observation gives their clearance from
the path's centre line (1.15 m for every one) and not where the car's body will be, so a
check on them can only read the car's offset, which a stopped car cannot change (it would
hold the car behind the parked one for good); and the one parked-car collision of town02's
100 routes is the body sweeping wide out of a curve, which the offset does not show."""


@dataclass(frozen=True)
class ShieldConfig:
    """The shield's settings, saved in an agent directory's `SHIELD_JSON`."""

    standoff_m: float = 1.5
    """Stop this far short of the hazard (front bumper to its near edge)."""
    trigger_mps2: float = 2.0
    """The shield acts only where stopping needs at least this deceleration: gentler
    stops are the actor's to make."""
    headroom: float = 1.25
    """Brake for this multiple of the deceleration needed."""
    conflict_s: float = 1.0
    """A walker counts as meeting the car when their times in its path come this close."""
    path_margin_m: float = 0.3
    """Swept width of the car's body either side, beyond its half width."""


def _walker_meets(gap: float, lat: float, v_lat: float, v: float, cfg: ShieldConfig) -> bool:
    """Whether a pedestrian `gap` m ahead, `lat` m off the path's centre line (left +) and
    walking `v_lat` m/s across it (left +), is inside the car's swept width while the car
    (at `v` m/s) passes their line."""
    reach = EGO_HALF_WIDTH_M + PEDESTRIAN_HALF_M + cfg.path_margin_m
    towards = -v_lat if lat > 0 else v_lat
    if abs(lat) <= reach:
        return True  # in the swept width now: they may stop there
    if towards <= 1e-3:
        return False
    t_in = (abs(lat) - reach) / towards
    t_out = (abs(lat) + reach) / towards
    vv = max(v, 0.1)
    t_arrive = gap / vv
    t_pass = (gap + 2 * EGO_HALF_LENGTH_M) / vv
    return t_in - cfg.conflict_s <= t_pass and t_arrive <= t_out + cfg.conflict_s


def meetings(obs: np.ndarray, env_config: EnvConfig, cfg: ShieldConfig
             ) -> list[tuple[float, str, float]]:
    """The hazards the car will meet, each as (the deceleration in m/s^2 that stops the car
    `standoff_m` short of it, its name in `SHIELD_HAZARDS`, its distance ahead in m)."""
    m = state_size(env_config)
    if len(obs) < m + N_HAZARD:
        return []
    v = max(float(obs[0]), 0.0)
    hz = obs[m:m + N_HAZARD]
    out = []

    def need(closing: float, gap: float) -> float:
        return closing ** 2 / (2.0 * max(gap - cfg.standoff_m, 0.05)) if closing > 0 else 0.0

    if hz[0] > 0.5:
        gap = float(hz[1]) * LEAD_RANGE_M
        closing = -float(hz[2]) * SPEED_SCALE_MPS  # ego's speed minus the lead's
        out.append((need(closing, gap), "lead_car", gap))
    if hz[8] > 0.5:
        gap = float(hz[9]) * PED_RANGE_M
        out.append((need(v, gap), "pedestrian", gap))
    if hz[16] > 0.5:
        gap = float(hz[17]) * PED_RANGE_M
        lat = float(hz[18]) * PED_LATERAL_SCALE_M
        v_lat = float(hz[19]) * PED_SPEED_SCALE_MPS
        if _walker_meets(gap, lat, v_lat, v, cfg):
            out.append((need(v, gap), "walker", gap))
    return out


def shielded(action: np.ndarray, obs: np.ndarray, env_config: EnvConfig, cfg: ShieldConfig
             ) -> tuple[np.ndarray, str | None]:
    """The action with the shield's brake applied where needed; and the hazard it braked
    for (None where it left the action alone)."""
    met = meetings(obs, env_config, cfg)
    if not met:
        return action, None
    throttle = float(action[1])
    if float(obs[0]) < 0.5 and throttle > 0.0:
        _, hazard, gap = min(met, key=lambda h: h[2])
        if gap < cfg.standoff_m:
            out = np.array(action, dtype=np.float32, copy=True)
            out[1] = -1.0
            return out, hazard
    need, hazard, _ = max(met)
    commanded = -throttle * (env_config.max_brake_mps2 if throttle < 0 else
                             env_config.max_accel_mps2)
    if need < cfg.trigger_mps2 or need <= commanded:
        return action, None
    out = np.array(action, dtype=np.float32, copy=True)
    out[1] = min(throttle, -min(1.0, cfg.headroom * need / env_config.max_brake_mps2))
    return out, hazard


SHIELD_JSON = "shield.json"
SHIELD_FORMAT, SHIELD_VERSION = "whydrive.agent-shield", 1
EXPECTED = (f"expected {{\"format\": \"{SHIELD_FORMAT}\", \"version\": {SHIELD_VERSION}, "
            f"\"config\": {{ShieldConfig's fields}}}} as `whydrive agent shield` writes it")


def shield_problem(cfg: ShieldConfig) -> tuple[str, str] | None:
    """The first of a shield's settings that is wrong and what it should be, as (field,
    "is X; expected Y"); None where all are right."""
    for f in fields(cfg):
        name, v = f.name, getattr(cfg, f.name)
        least = 1.0 if name == "headroom" else 0.0
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) \
                or v < least:
            return name, f"is {v!r}; expected a finite number at least {least:g}"
    return None


def write_shield(model_dir: str | Path, cfg: ShieldConfig) -> Path:
    """Give an agent directory its shield (`SHIELD_JSON`); returns the file's path. Settings
    `read_shield` would refuse raise ValueError, and nothing is written."""
    path = Path(model_dir) / SHIELD_JSON
    problem = shield_problem(cfg)
    if problem is not None:
        raise ValueError(f"{path}: shield config field {problem[0]} {problem[1]}")
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps({"format": SHIELD_FORMAT, "version": SHIELD_VERSION,
                               "config": to_dict(cfg)}, indent=2, allow_nan=False) + "\n")
    os.replace(tmp, path)
    return path


def read_shield(model_dir: str | Path) -> ShieldConfig | None:
    """An agent directory's shield, or None where it has none. A malformed file raises
    ValueError in one sentence naming it."""
    path = Path(model_dir) / SHIELD_JSON
    if not path.exists():
        return None
    try:
        data = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: not JSON ({type(e).__name__}); {EXPECTED}") from None
    if not isinstance(data, dict) or data.get("format") != SHIELD_FORMAT or \
            not isinstance(data.get("config"), dict):
        raise ValueError(f"{path}: field format is not {SHIELD_FORMAT!r} with a config "
                         f"object; {EXPECTED}")
    if data.get("version") != SHIELD_VERSION:
        raise ValueError(f"{path}: field version is {data.get('version')!r}; {EXPECTED}")
    cfg = from_dict(ShieldConfig, data["config"], where=f"{path}: config")
    problem = shield_problem(cfg)
    if problem is not None:
        raise ValueError(f"{path}: config field {problem[0]} {problem[1]}")
    return cfg
