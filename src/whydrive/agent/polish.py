"""The final polish of an agent's actor (`AgentConfig.polish_steps` and after): fitting it
to the expert-labelled states with an error-weighted loss, and DAgger rounds on the
polished actor itself (Ross et al. 2011). Not the paper's."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch as th
from gymnasium.utils import seeding

from whydrive.agent.ddpg import Demonstrations, TwoRateDDPG
from whydrive.agent.wrappers import RewardScale
from whydrive.env.town_env import TownDriveEnv


def weighted_bc_loss(pred: th.Tensor, target: th.Tensor, weight: float = 10.0) -> th.Tensor:
    """Squared error, each sample's weighted by 1 + `weight` |error| (not differentiated
    through): the samples the actor gets most wrong count most."""
    err = pred - target
    return (err ** 2 * (1.0 + weight * err.abs().detach())).mean()


def reset_actor(model: TwoRateDDPG, seed: int) -> None:
    """Re-initialise the actor's layers (PyTorch's default initialisation) from `seed`."""
    gen_state = th.random.get_rng_state()
    th.manual_seed(seed)
    for m in model.actor.modules():
        if hasattr(m, "reset_parameters"):
            m.reset_parameters()
    th.random.set_rng_state(gen_state)


def fit_actor(model: TwoRateDDPG, demos: Demonstrations, steps: int,
              rng: np.random.Generator, loss_fn=None, lr: float = 3e-4, batch: int = 256,
              cosine: bool = False, ema: float = 0.0) -> float:
    """Fit the actor to `demos` for `steps` Adam steps of `loss_fn` (default
    `weighted_bc_loss`), with `cosine` the learning rate annealed to 0 over them; with
    `ema` in (0, 1) the actor ends as the exponential moving average of its weights over
    the steps (decay `ema`). The target actor is set to it. Returns the last loss."""
    loss_fn = loss_fn or weighted_bc_loss
    opt = th.optim.Adam(model.actor.parameters(), lr=lr)
    sched = th.optim.lr_scheduler.CosineAnnealingLR(opt, steps) if cosine else None
    params = list(model.actor.parameters())
    avg = [p.detach().clone() for p in params] if ema else None
    loss = th.zeros(())
    for _ in range(steps):
        obs, act = demos.sample(batch, rng)
        loss = loss_fn(model.actor(obs), act)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if sched is not None:
            sched.step()
        if avg is not None:
            with th.no_grad():
                for a, p in zip(avg, params, strict=True):
                    a.lerp_(p, 1.0 - ema)
    if avg is not None:
        with th.no_grad():
            for a, p in zip(avg, params, strict=True):
                p.copy_(a)
    model.actor_target.load_state_dict(model.actor.state_dict())
    return float(loss.detach())


def dagger_on_polished(env: RewardScale, model: TwoRateDDPG, expert, divisors: np.ndarray,
                       demos: Demonstrations, rounds: int, episodes: int, route_seed: int,
                       refit: Callable[[Demonstrations, int], object]) -> list[dict]:
    """DAgger on the polished actor (`AgentConfig.polish_rounds`; Ross et al. 2011): each
    of `rounds` drives `episodes` routes of `env` (drawn from `route_seed`) with the actor,
    no noise, no learning; `demos` (extended in place) gets the expert's action on every
    state it reaches, then `refit(demos, round)` fits the actor. Returns each round's
    goals and states."""
    base_env: TownDriveEnv = env.unwrapped
    base_env.np_random, _ = seeding.np_random(route_seed)
    out = []
    for r in range(rounds):
        goals = states = 0
        for _ in range(episodes):
            obs, _ = env.reset()
            while True:
                demos.add(obs, expert.act(obs * divisors))
                with th.no_grad():
                    action = model.actor(th.as_tensor(obs[None])).numpy()[0]
                obs, _, terminated, truncated, info = env.step(action.astype(np.float32))
                states += 1
                if terminated or truncated:
                    goals += info["outcome"] == "goal"
                    break
        refit(demos, r)
        out.append({"round": r, "goals": goals, "states": states})
    return out
