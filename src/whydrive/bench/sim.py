"""State-only physics throughput: 30 Hz ticks per second, observation and reward included."""

from __future__ import annotations

import math
import statistics
import time

import gymnasium as gym
import numpy as np


def _steer_to(obs: np.ndarray) -> np.ndarray:
    """A near-free proportional driver (aim at the third waypoint), so that episodes last as
    long as real drives do; its cost is part of the figure and is about 1 us."""
    wx, wy = float(obs[7]), float(obs[8])
    steer = max(-1.0, min(1.0, 2.0 * math.atan2(wy, wx)))
    return np.array([steer, 0.3 if obs[0] < 6.0 else 0.0], dtype=np.float32)


def sim_steps_per_s(town: str = "town01", steps: int = 30_000, runs: int = 5,
                    seed: int = 0) -> dict:
    """Median env steps (30 Hz physics ticks, observation, reward and ground truth
    included) per second over `runs` runs of `steps` steps on random routes. Resets (new
    A* routes) are in the time, since training pays for them too."""
    import whydrive.env  # noqa: F401  (registers the envs)

    env_id = {"town01": "whydrive/Town01-v0", "town02": "whydrive/Town02-v0"}[town]
    env = gym.make(env_id)
    rng = np.random.default_rng(seed)
    rates = []
    for _ in range(runs):
        obs, _ = env.reset(seed=int(rng.integers(1 << 31)))
        t0 = time.perf_counter()
        for _k in range(steps):
            obs, _, terminated, truncated, _ = env.step(_steer_to(obs))
            if terminated or truncated:
                obs, _ = env.reset()
        rates.append(steps / (time.perf_counter() - t0))
    env.close()
    return {"steps_per_s": round(statistics.median(rates), 1),
            "runs": [round(r, 1) for r in rates], "town": town, "steps_per_run": steps}
