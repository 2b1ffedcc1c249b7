"""Benchmark: train the DDPG driver for 500 episodes, then evaluate it on new routes.

Prints one JSON line:
  {"episodes", "wall_s", "success_town01", "success_town02", "mean_speed_town01_mps", ...}
Training runs on town01 (AgentConfig defaults, seed --seed); evaluation drives --routes random
routes of town01 and of town02 (never trained on) from --eval-seed, with the default EnvConfig
route range (200 m - 2 km) and the agent's action repeat.

    .venv/bin/python benchmarks/agent_train.py --out runs/agent-bench [--export models/agent-town01]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

from whydrive.agent.evaluate import evaluate_driver
from whydrive.agent.policy import load_agent_policy
from whydrive.agent.train import AgentConfig, export_agent, read_episodes, train_agent
from whydrive.config import EnvConfig


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=500)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("runs/agent-bench"))
    p.add_argument("--routes", type=int, default=50)
    p.add_argument("--eval-seed", type=int, default=10_000)
    p.add_argument("--resume", action="store_true")
    p.add_argument("--eval-only", action="store_true", help="evaluate --out without training")
    p.add_argument("--export", type=Path, default=None,
                   help="copy the trained model (no replay buffer) to this directory")
    p.add_argument("--progress", action="store_true")
    args = p.parse_args(argv)

    config = replace(AgentConfig(), episodes=args.episodes, seed=args.seed)
    t0 = time.perf_counter()
    if not args.eval_only:
        train_agent(config, args.out, resume=args.resume, progress=args.progress)
    train_wall = time.perf_counter() - t0
    meta = json.loads((args.out / "agent.json").read_text())
    rows = read_episodes(args.out)
    make_policy = load_agent_policy(args.out)
    env_config = EnvConfig(action_repeat=meta["config"]["action_repeat"])
    result = {"episodes": meta["episodes_done"], "wall_s": round(meta["wall_s"], 1),
              "train_env_steps": meta["env_steps"], "seed": args.seed,
              "eval_seed": args.eval_seed, "eval_routes": args.routes,
              "train_success_last50": sum(r["outcome"] == "goal" for r in rows[-50:])
              / max(1, len(rows[-50:]))}
    if not args.eval_only:
        result["process_wall_s"] = round(train_wall, 1)
    for town in ("town01", "town02"):
        t1 = time.perf_counter()
        ev = evaluate_driver(town, make_policy, args.routes, args.eval_seed,
                             env_config=env_config)
        result[f"success_{town}"] = ev["success_rate"]
        result[f"mean_speed_{town}_mps"] = round(ev["mean_speed_mps"], 3)
        result[f"departure_{town}"] = ev["departure_rate"]
        result[f"collision_{town}"] = ev["collision_rate"]
        result[f"timeout_{town}"] = ev["timeout_rate"]
        result[f"eval_wall_{town}_s"] = round(time.perf_counter() - t1, 1)
    if args.export:
        export_agent(args.out, args.export)
        result["exported"] = str(args.export)
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main(sys.argv[1:])
