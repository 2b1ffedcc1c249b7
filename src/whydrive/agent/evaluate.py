"""Evaluate a driver (expert or agent) on random routes: success, departures, speed."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from whydrive.config import EnvConfig
from whydrive.env.town_env import TownDriveEnv
from whydrive.world.town import Town

Policy = Callable[[np.ndarray], np.ndarray]


@dataclass
class EpisodeResult:
    outcome: str
    reward: float
    steps: int
    distance_m: float
    time_s: float

    @property
    def mean_speed_mps(self) -> float:
        return self.distance_m / self.time_s if self.time_s > 0 else 0.0


def run_episode(env: TownDriveEnv, policy: Policy, seed: int | None = None,
                reset: Callable[[], None] | None = None) -> EpisodeResult:
    obs, info = env.reset(seed=seed)
    if reset:
        reset()
    total = 0.0
    while True:
        obs, r, terminated, truncated, info = env.step(policy(obs))
        total += r
        if terminated or truncated:
            break
    return EpisodeResult(info["outcome"], total, env.steps, info["progress_m"], info["t_s"])


def evaluate_driver(town: str | Town, make_policy: Callable[[EnvConfig], tuple[Policy, Callable]],
                    routes: int, seed: int, env_config: EnvConfig | None = None,
                    progress: Callable[[int, EpisodeResult], None] | None = None) -> dict:
    """Drive `routes` random routes (route k from seed + k) and summarise the outcomes."""
    env = TownDriveEnv(town, env_config)
    policy, reset = make_policy(env.config)
    results = []
    for k in range(routes):
        res = run_episode(env, policy, seed=seed + k, reset=reset)
        results.append(res)
        if progress:
            progress(k, res)
    n = len(results)
    outcomes = [r.outcome for r in results]
    dist = sum(r.distance_m for r in results)
    time_s = sum(r.time_s for r in results)
    return {
        "routes": n,
        "success_rate": outcomes.count("goal") / n,
        "departure_rate": outcomes.count("departure") / n,
        "collision_rate": outcomes.count("collision") / n,
        "timeout_rate": outcomes.count("timeout") / n,
        "mean_speed_mps": dist / time_s if time_s else 0.0,
        "town": env.town.name,
        "seed": seed,
    }
