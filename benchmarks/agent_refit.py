"""Prints JSON: a traffic agent's actor refit to its run's demonstrations (with --dagger,
every state the agent reached, labelled by the expert), then driven on town02 busy routes.

Which loss makes the final polish (`AgentConfig.polish_steps`) worth it: plain squared
error against the error-weighted one (`weighted_bc_loss`), from a fresh actor.

    python benchmarks/agent_refit.py --run runs/agent-dagger-a0.5 --loss weighted
    python benchmarks/agent_refit.py --run runs/agent-dagger-a0.5 --loss mse
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from whydrive.agent.ddpg import Demonstrations, TwoRateDDPG
from whydrive.agent.evaluate import evaluate_driver
from whydrive.agent.polish import fit_actor, reset_actor, weighted_bc_loss
from whydrive.agent.train import DEMOS, MODEL_ZIP
from whydrive.agent.wrappers import ObservationScaling
from whydrive.config import EnvConfig


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--run", type=Path, required=True, help="an agent training run directory")
    ap.add_argument("--loss", choices=("weighted", "mse"), default="weighted")
    ap.add_argument("--steps", type=int, default=30000)
    ap.add_argument("--routes", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--weight", type=float, default=10.0,
                    help="the weighted loss's 1 + WEIGHT |error|")
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--keep-actor", action="store_true",
                    help="refit the run's own (trained) actor instead of a fresh one")
    ap.add_argument("--cosine", action="store_true",
                    help="anneal the learning rate to 0 (cosine) over the steps")
    ap.add_argument("--ema", type=float, default=0.0,
                    help="end on the moving average of the weights (decay EMA)")
    ap.add_argument("--rounds", type=int, default=0,
                    help="DAgger rounds after the refit: the refit actor drives "
                         "--round-episodes town01 episodes, the expert labels them, refit on")
    ap.add_argument("--round-episodes", type=int, default=20)
    ap.add_argument("--round-steps", type=int, default=10000)
    ap.add_argument("--town", default="town02")
    ap.add_argument("--route-seed", type=int, default=0,
                    help="route k is drawn from ROUTE_SEED + k (pick variants on other "
                         "routes than the bar's 0-99)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    model = TwoRateDDPG.load(args.run / MODEL_ZIP, device="cpu", buffer_size=1)
    if not args.keep_actor:
        reset_actor(model, args.seed)
    d = np.load(args.run / DEMOS)
    demos = Demonstrations(d["observations"], d["actions"])
    def weighted(pred, target):
        return weighted_bc_loss(pred, target, args.weight)

    loss = fit_actor(model, demos, args.steps, np.random.default_rng(args.seed),
                     weighted if args.loss == "weighted" else F.mse_loss, lr=args.lr,
                     cosine=args.cosine, ema=args.ema)
    rounds = []
    if args.rounds:
        from whydrive.agent.expert import ExpertDriver
        from whydrive.agent.polish import dagger_on_polished
        from whydrive.agent.train import agent_config_from_json, make_training_env, read_agent_json

        cfg = agent_config_from_json(read_agent_json(args.run), str(args.run))
        env = make_training_env(cfg)
        expert = ExpertDriver(env.unwrapped.config)
        div = ObservationScaling.for_env(env.unwrapped.config).divisors()
        last = [loss]

        def refit(d: Demonstrations, r: int) -> None:
            last[0] = fit_actor(model, d, args.round_steps,
                                np.random.default_rng([args.seed, 7, r]), weighted,
                                lr=args.lr, ema=args.ema)

        rounds = dagger_on_polished(env, model, expert, div, demos, args.rounds,
                                    args.round_episodes, 10_000 + args.seed, refit)
        loss = last[0]
        env.close()
    env_cfg = EnvConfig(traffic="busy", action_repeat=3)
    divisors = ObservationScaling.for_env(env_cfg).divisors()

    def make_policy(_cfg):
        def policy(obs):
            x = torch.as_tensor((obs / divisors)[None].astype(np.float32))
            with torch.no_grad():
                return model.actor(x).numpy()[0]
        return policy, lambda: None

    r = evaluate_driver(args.town, make_policy, args.routes, args.route_seed, env_cfg)
    print(json.dumps({"run": str(args.run), "loss": args.loss, "steps": args.steps,
                      "weight": args.weight, "lr": args.lr,
                      "keep_actor": args.keep_actor, "cosine": args.cosine, "ema": args.ema,
                      "seed": args.seed, "rounds": rounds, "town": args.town,
                      "route_seed": args.route_seed,
                      "demonstrations": len(demos), "last_loss": loss,
                      **{k: r[k] for k in ("routes", "success_rate", "collisions_by_class",
                                           "red_light_violations", "speed_limit_excess_s",
                                           "mean_speed_mps", "failed_routes")}}))


if __name__ == "__main__":
    main()
