"""Prints JSON: the expert driver on 100 random routes in town01 and town02 with `busy`
traffic, under SUMO's actuated signals (the default) and fixed-time ones, with every figure
of `whydrive driver eval --traffic busy --json` (success, collisions by class, red-light
violations, mean speed with and without the time stopped).

    python benchmarks/expert_traffic.py [ROUTES] [--signals actuated,fixed] [--towns town01,town02]
"""

import argparse
import dataclasses
import json
import time

from whydrive.agent.evaluate import evaluate_driver
from whydrive.agent.expert import expert_policy
from whydrive.config import EnvConfig
from whydrive.world.traffic.config import PRESETS

if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("routes", type=int, nargs="?", default=100)
    ap.add_argument("--signals", default="actuated,fixed")
    ap.add_argument("--towns", default="town01,town02")
    args = ap.parse_args()
    out = {}
    for signals in args.signals.split(","):
        cfg = dataclasses.replace(PRESETS["busy"], signals=signals)
        for town in args.towns.split(","):
            t0 = time.perf_counter()
            res = evaluate_driver(town, expert_policy, args.routes, 0, EnvConfig(traffic=cfg))
            res["wall_s"] = round(time.perf_counter() - t0, 1)
            res["signals"] = signals
            out[f"{town}/{signals}"] = res
    print(json.dumps(out))
