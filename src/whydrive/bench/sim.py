"""State-only physics throughput: 30 Hz ticks per second, observation and reward included.

With `traffic` (a preset name) the env runs SUMO's traffic too: every tick moves the ego in
SUMO, steps SUMO, reads every actor, checks collisions and stop lines, and each step builds
the hazard features and the `info` with every actor in the car's frame.
"""

from __future__ import annotations

import math
import os
import statistics
import time

import gymnasium as gym
import numpy as np

from whydrive.env.hazards import LEAD_RANGE_M, LIGHT_RANGE_M, PARKED_RANGE_M, PED_RANGE_M

_STATE = 33  # the paper's state of the default EnvConfig: (v, d, phi) and 15 waypoints


def _steer_to(obs: np.ndarray) -> np.ndarray:
    """A near-free proportional driver (aim at the third waypoint), so that episodes last as
    long as real drives do; its cost is part of the figure and is about 1 us."""
    wx, wy = float(obs[7]), float(obs[8])
    steer = max(-1.0, min(1.0, 2.0 * math.atan2(wy, wx)))
    return np.array([steer, 0.3 if obs[0] < 6.0 else 0.0], dtype=np.float32)


def _steer_to_in_traffic(obs: np.ndarray) -> np.ndarray:
    """`_steer_to` aiming at the second waypoint, slower into bends, and braking for what
    the hazard features show close ahead (a car, a red or yellow light, a pedestrian, a
    parked car in the way), so that episodes in traffic last about as long as drives do:
    each reset starts a new SUMO simulation (about 0.1-0.2 s)."""
    wx, wy = float(obs[5]), float(obs[6])
    steer = max(-1.0, min(1.0, 2.0 * math.atan2(wy, wx)))
    # Slower where the route bends ahead (a junction turn), where `_steer_to` runs wide.
    v_max = 4.0 if abs(float(obs[14])) > 1.5 else 6.0
    h = obs[_STATE:]
    brake = ((h[0] > 0.5 and h[1] * LEAD_RANGE_M < 8.0)
             or (h[3] > 0.5 and h[5] < 0.5 and h[4] * LIGHT_RANGE_M < 12.0)
             or (h[8] > 0.5 and h[9] * PED_RANGE_M < 10.0)
             or (h[16] > 0.5 and h[17] * PED_RANGE_M < 10.0)
             or (h[12] > 0.5 and h[14] < 0.55 and h[13] * PARKED_RANGE_M < 8.0))
    if brake:
        return np.array([steer, -1.0], dtype=np.float32)
    v = float(obs[0])
    return np.array([steer, 0.3 if v < v_max else (-0.3 if v > v_max + 0.5 else 0.0)],
                    dtype=np.float32)


def sim_steps_per_s(town: str = "town01", steps: int = 30_000, runs: int = 5,
                    seed: int = 0, traffic: str = "none") -> dict:
    """Median env steps (30 Hz physics ticks, observation, reward and ground truth
    included) per second over `runs` runs of `steps` steps on random routes. Resets (new
    A* routes, and in traffic a new SUMO simulation) are in the time, since training pays
    for them too.

    `steps_per_s` is wall-clock; `cpu_steps_per_s` counts this process's CPU time only
    (SUMO runs in it, through libsumo), which is what the code costs when the machine's
    cores are shared with other work."""
    import whydrive.env  # noqa: F401  (registers the envs)
    from whydrive.config import EnvConfig

    env_id = {"town01": "whydrive/Town01-v0", "town02": "whydrive/Town02-v0"}[town]
    env = gym.make(env_id, config=EnvConfig(traffic=traffic))
    driver = _steer_to if traffic == "none" else _steer_to_in_traffic
    rng = np.random.default_rng(seed)
    rates, cpu_rates, resets = [], [], []
    try:
        for _ in range(runs):
            obs, _ = env.reset(seed=int(rng.integers(1 << 31)))
            n_resets = 0
            t0, c0 = time.perf_counter(), time.process_time()
            for _k in range(steps):
                obs, _, terminated, truncated, _ = env.step(driver(obs))
                if terminated or truncated:
                    obs, _ = env.reset()
                    n_resets += 1
            rates.append(steps / (time.perf_counter() - t0))
            cpu_rates.append(steps / max(time.process_time() - c0, 1e-9))
            resets.append(n_resets)
    finally:
        env.close()
    out = {"steps_per_s": round(statistics.median(rates), 1),
           "cpu_steps_per_s": round(statistics.median(cpu_rates), 1),
           "runs": [round(r, 1) for r in rates], "town": town, "steps_per_run": steps,
           "traffic": traffic, "resets_per_run": resets,
           "load_average_1min": round(os.getloadavg()[0], 2)}
    if traffic != "none":
        from whydrive.world.traffic.config import TrafficConfig

        cfg = TrafficConfig.preset(traffic)
        out["actors"] = {"cars": cfg.cars, "parked_cars": cfg.parked_cars,
                         "pedestrians": cfg.pedestrians + cfg.jaywalkers}
    return out
