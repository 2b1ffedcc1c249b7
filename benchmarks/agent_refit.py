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
from whydrive.agent.train import DEMOS, MODEL_ZIP, fit_actor, weighted_bc_loss
from whydrive.agent.wrappers import ObservationScaling
from whydrive.config import EnvConfig


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--run", type=Path, required=True, help="an agent training run directory")
    ap.add_argument("--loss", choices=("weighted", "mse"), default="weighted")
    ap.add_argument("--steps", type=int, default=30000)
    ap.add_argument("--routes", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    model = TwoRateDDPG.load(args.run / MODEL_ZIP, device="cpu", buffer_size=1)
    for m in model.actor.modules():
        if hasattr(m, "reset_parameters"):
            m.reset_parameters()
    d = np.load(args.run / DEMOS)
    demos = Demonstrations(d["observations"], d["actions"])
    loss = fit_actor(model, demos, args.steps, np.random.default_rng(args.seed),
                     weighted_bc_loss if args.loss == "weighted" else F.mse_loss, lr=1e-3)
    env_cfg = EnvConfig(traffic="busy", action_repeat=3)
    divisors = ObservationScaling.for_env(env_cfg).divisors()

    def make_policy(_cfg):
        def policy(obs):
            x = torch.as_tensor((obs / divisors)[None].astype(np.float32))
            with torch.no_grad():
                return model.actor(x).numpy()[0]
        return policy, lambda: None

    r = evaluate_driver("town02", make_policy, args.routes, 0, env_cfg)
    print(json.dumps({"run": str(args.run), "loss": args.loss, "steps": args.steps,
                      "demonstrations": len(demos), "last_loss": loss,
                      **{k: r[k] for k in ("routes", "success_rate", "collisions_by_class",
                                           "red_light_violations", "speed_limit_excess_s",
                                           "mean_speed_mps", "failed_routes")}}))


if __name__ == "__main__":
    main()
