"""Evaluate a driver (expert or agent) on random routes: success, departures, speed.

In traffic (`EnvConfig.traffic` other than "none") the summary adds the rules' figures:
collisions by the class of what was hit, red-light violations, time over the speed limit,
time stopped and the largest lateral acceleration.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from whydrive.config import EnvConfig
from whydrive.env.town_env import TownDriveEnv
from whydrive.world.town import Town

Policy = Callable[[np.ndarray], np.ndarray]

COLLISION_CLASSES = ("car", "parked_car", "pedestrian", "prop")


@dataclass
class EpisodeResult:
    outcome: str
    reward: float
    steps: int
    distance_m: float
    time_s: float
    # In traffic only (else their defaults):
    collision_with: str = "none"
    red_light_violations: int = 0
    speed_limit_excess_s: float = 0.0
    time_stopped_s: float = 0.0
    max_lateral_accel_mps2: float = 0.0
    shield_steps: dict[str, int] | None = None
    """A driver with a safety shield (`agent.shield`): the steps on which it braked, by the
    hazard it braked for; None for a driver without one."""

    @property
    def mean_speed_mps(self) -> float:
        return self.distance_m / self.time_s if self.time_s > 0 else 0.0


def run_episode(env: TownDriveEnv, policy: Policy, seed: int | None = None,
                reset: Callable[[], None] | None = None) -> EpisodeResult:
    obs, info = env.reset(seed=seed)
    if reset:
        reset()
    total = 0.0
    owner = getattr(policy, "__self__", None)
    shield = {} if getattr(owner, "shield", None) is not None else None
    while True:
        obs, r, terminated, truncated, info = env.step(policy(obs))
        if shield is not None and owner.last_shield is not None:
            shield[owner.last_shield] = shield.get(owner.last_shield, 0) + 1
        total += r
        if terminated or truncated:
            break
    res = EpisodeResult(info["outcome"], total, env.steps, info["progress_m"], info["t_s"],
                        shield_steps=shield)
    if "red_light_violations" in info:
        res.collision_with = info["collision_with"]
        res.red_light_violations = info["red_light_violations"]
        res.speed_limit_excess_s = info["speed_limit_excess_s"]
        res.time_stopped_s = info["time_stopped_s"]
        res.max_lateral_accel_mps2 = info["max_lateral_accel_mps2"]
    return res


def evaluate_driver(town: str | Town, make_policy: Callable[[EnvConfig], tuple[Policy, Callable]],
                    routes: int, seed: int, env_config: EnvConfig | None = None,
                    progress: Callable[[int, EpisodeResult], None] | None = None) -> dict:
    """Drive `routes` random routes (route k from seed + k) and summarise the outcomes."""
    env = TownDriveEnv(town, env_config)
    try:
        policy, reset = make_policy(env.config)
        results = []
        for k in range(routes):
            res = run_episode(env, policy, seed=seed + k, reset=reset)
            results.append(res)
            if progress:
                progress(k, res)
    finally:
        env.close()
    n = len(results)
    outcomes = [r.outcome for r in results]
    dist = sum(r.distance_m for r in results)
    time_s = sum(r.time_s for r in results)
    summary = {
        "routes": n,
        "success_rate": outcomes.count("goal") / n,
        "departure_rate": outcomes.count("departure") / n,
        "collision_rate": outcomes.count("collision") / n,
        "timeout_rate": outcomes.count("timeout") / n,
        "mean_speed_mps": dist / time_s if time_s else 0.0,
        "town": env.town.name,
        "seed": seed,
    }
    if env.config.has_traffic:
        traffic = env.config.traffic
        summary["traffic"] = traffic if isinstance(traffic, str) else "custom"
        summary["collisions_by_class"] = {
            c: sum(r.collision_with == c for r in results) for c in COLLISION_CLASSES}
        summary["red_light_violations"] = sum(r.red_light_violations for r in results)
        summary["speed_limit_excess_s"] = round(sum(r.speed_limit_excess_s for r in results), 3)
        stopped = sum(r.time_stopped_s for r in results)
        summary["time_stopped_s"] = round(stopped, 3)
        # Red lights cycle in about 50 s: much of the time in traffic is spent waiting.
        summary["mean_moving_speed_mps"] = dist / (time_s - stopped) if time_s > stopped \
            else 0.0
        summary["max_lateral_accel_mps2"] = round(
            max(r.max_lateral_accel_mps2 for r in results), 3)
        summary["failed_routes"] = [seed + k for k, r in enumerate(results)
                                    if r.outcome != "goal"]
    if results and results[0].shield_steps is not None:
        from whydrive.agent.shield import SHIELD_HAZARDS

        steps = sum(r.steps for r in results)
        by = {h: sum(r.shield_steps.get(h, 0) for r in results) for h in SHIELD_HAZARDS}
        summary["shield"] = {"steps": sum(by.values()), "share_of_steps":
                             round(sum(by.values()) / steps, 5) if steps else 0.0,
                             "steps_by_hazard": by,
                             "routes": sum(bool(r.shield_steps) for r in results)}
    return summary
