"""Prints JSON: where the expert's time goes in `busy` traffic, and what the signals cost it.

Drives the expert on ROUTES random routes (route k from seed k, as `whydrive driver eval`)
per town and classes every tick it stands at a red or yellow light (stopped, its stop line
within 30 m) by what its junction's signal program is doing then:
  other_green   another approach's green
  walk          the zebras' walk phase
  yellow        a yellow (its own approach's or another's)
  all_red       every approach red between phases (after a yellow, before and after a walk)
Beside it: the mean speed, the mean speed while moving, the signalised stop lines per route
and the mean wait at one. `mean_speed_without_waits_mps` is the mean speed the same drives
would have had with no time at red at all: the most any signal plan could give them.

    python benchmarks/red_light_waits.py [ROUTES] [--towns town01,town02]
"""

import argparse
import json
import time

import numpy as np

from whydrive.agent.expert import ExpertDriver
from whydrive.config import EnvConfig
from whydrive.env.town_env import STOPPED_MPS, TownDriveEnv
from whydrive.world.traffic import DT

WAIT_LINE_M = 30.0


def _phase_kind(traffic, junction: str) -> str:
    api = traffic._api
    phase = api.trafficlight.getPhase(junction)
    if phase == traffic._walk_phase.get(junction):
        return "walk"
    if phase < len(traffic._lights_of[junction]):
        return "other_green"
    state = api.trafficlight.getRedYellowGreenState(junction)
    return "yellow" if "y" in state else "all_red"


def waits(town: str, routes: int) -> dict:
    env = TownDriveEnv(town, EnvConfig(traffic="busy"))
    driver = ExpertDriver(env.config)
    by_kind = dict.fromkeys(("other_green", "walk", "yellow", "all_red"), 0.0)
    lengths, total_s, distance_m, stopped_s, stop_lines, goals = [], 0.0, 0.0, 0.0, 0, 0
    t0 = time.perf_counter()
    try:
        for k in range(routes):
            obs, info = env.reset(seed=k)
            driver.reset()
            stop_lines += len(env.hazards.stops)
            run = 0
            while True:
                obs, _, terminated, truncated, info = env.step(driver.act(obs))
                at_red = (info["speed_mps"] < STOPPED_MPS and info["light_state"] in ("r", "y")
                          and 0.0 <= info["stop_line_m"] < WAIT_LINE_M)
                if at_red:
                    run += 1
                    light = env.traffic.lights()[info["light_id"]]
                    by_kind[_phase_kind(env.traffic, light.junction)] += DT
                elif run:
                    lengths.append(run * DT)
                    run = 0
                if terminated or truncated:
                    break
            if run:
                lengths.append(run * DT)
            goals += info["outcome"] == "goal"
            total_s += info["t_s"]
            distance_m += info["progress_m"]
            stopped_s += info["time_stopped_s"]
    finally:
        env.close()
    at_red = sum(lengths)
    return {
        "town": town, "routes": routes, "success_rate": goals / routes,
        "mean_speed_mps": round(distance_m / total_s, 3),
        "mean_moving_speed_mps": round(distance_m / (total_s - stopped_s), 3),
        "mean_speed_without_waits_mps": round(distance_m / (total_s - at_red), 3),
        "share_of_time_at_red": round(at_red / total_s, 3),
        "signalised_stop_lines_per_route": round(stop_lines / routes, 2),
        "waits": len(lengths),
        "mean_wait_s": round(float(np.mean(lengths)), 2) if lengths else 0.0,
        "median_wait_s": round(float(np.median(lengths)), 2) if lengths else 0.0,
        "wait_s_by_phase": {k: round(v, 1) for k, v in by_kind.items()},
        "wall_s": round(time.perf_counter() - t0, 1),
    }


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("routes", type=int, nargs="?", default=100)
    ap.add_argument("--towns", default="town01,town02")
    args = ap.parse_args()
    print(json.dumps({town: waits(town, args.routes) for town in args.towns.split(",")}))
