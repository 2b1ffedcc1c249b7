"""Prints {"steps_per_s": ...}: state-only 30 Hz env steps per second on town01 routes."""

import json

from whydrive.bench.sim import sim_steps_per_s

if __name__ == "__main__":
    print(json.dumps(sim_steps_per_s()))
