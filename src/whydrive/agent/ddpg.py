"""DDPG with separate actor and critic learning rates (PAPER.md section 1, Table II).

The paper trains the actor at 1e-4 and the critic at 1e-3. Stable-Baselines3's DDPG has one
`learning_rate` schedule, and `TD3.train` re-applies it to *both* optimizers at every call
(`_update_learning_rate([actor.optimizer, critic.optimizer])`), so setting an optimizer's rate
by hand once would be undone at the first gradient step. `TwoRateDDPG` keeps a schedule per
network and overrides `_update_learning_rate` to give each optimizer its own; everything else
(the update rule, target networks, replay buffer) is SB3's DDPG unchanged.

With demonstrations (`set_demonstrations`) the actor's loss gains a behaviour-cloning term,
TD3+BC's (Fujimoto and Gu 2021): -alpha Q(s, mu(s)) / mean|Q| on the replay batch plus the
squared error of mu on a batch of the demonstrations, alpha 2.5. Without it, an actor fitted
to the expert and then updated by a critic that has seen little but the expert's actions
drifts to actions the critic overrates and forgets how to drive within a few hundred steps
(measured in traffic: episodes ended after 9 steps from the first update on).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
import torch.nn.functional as F
from stable_baselines3 import DDPG
from stable_baselines3.common.type_aliases import GymEnv, Schedule
from stable_baselines3.common.utils import FloatSchedule, polyak_update, update_learning_rate

ACTOR_LR = 1e-4
"""Actor learning rate (paper Table II)."""
CRITIC_LR = 1e-3
"""Critic learning rate (paper Table II)."""


class TwoRateDDPG(DDPG):
    """SB3 DDPG whose actor and critic optimizers follow their own learning-rate schedules.

    :param actor_learning_rate: Adam rate of the actor (paper: 1e-4), a float or a schedule of
        the progress remaining (1 -> 0), as SB3's `learning_rate`.
    :param critic_learning_rate: Adam rate of the critic (paper: 1e-3).
    Every other keyword is SB3 `DDPG`'s; `learning_rate` is not accepted (it would be ambiguous).
    """

    def __init__(self, policy: str | type, env: GymEnv | str | None,
                 actor_learning_rate: float | Schedule = ACTOR_LR,
                 critic_learning_rate: float | Schedule = CRITIC_LR,
                 _init_setup_model: bool = True, **kwargs: Any) -> None:
        if "learning_rate" in kwargs:
            raise TypeError("TwoRateDDPG takes actor_learning_rate and critic_learning_rate, "
                            "not learning_rate")
        self.actor_learning_rate = actor_learning_rate
        self.critic_learning_rate = critic_learning_rate
        # SB3 builds both optimizers from `learning_rate`; give it the critic's and set the
        # actor's in `_setup_model`.
        super().__init__(policy, env, learning_rate=critic_learning_rate,
                         _init_setup_model=False, **kwargs)
        if _init_setup_model:
            self._setup_model()

    demo_observations: th.Tensor | None = None
    demo_actions: th.Tensor | None = None
    bc_alpha: float = 2.5

    def set_demonstrations(self, observations: np.ndarray, actions: np.ndarray,
                           alpha: float = 2.5, seed: int = 0) -> None:
        """Keep the actor near these (scaled) observations' actions while it learns."""
        self.demo_observations = th.as_tensor(observations, dtype=th.float32)
        self.demo_actions = th.as_tensor(actions, dtype=th.float32)
        self.bc_alpha = alpha
        self._demo_rng = np.random.default_rng(seed)

    def critic_step(self, d) -> float:
        """One gradient step of the critic towards DDPG's TD target on replay batch `d`
        (no target policy noise); returns its loss."""
        with th.no_grad():
            next_q = th.cat(self.critic_target(d.next_observations,
                                               self.actor_target(d.next_observations)),
                            dim=1).min(dim=1, keepdim=True)[0]
            target = d.rewards + (1 - d.dones) * self.gamma * next_q
        loss = sum(F.mse_loss(q, target) for q in self.critic(d.observations, d.actions))
        self.critic.optimizer.zero_grad()
        loss.backward()
        self.critic.optimizer.step()
        return float(loss.detach())

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        if self.demo_observations is None:
            return super().train(gradient_steps, batch_size)
        # SB3's TD3.train for DDPG (one critic, no target policy noise, no policy delay),
        # with the actor's loss of TD3+BC.
        self.policy.set_training_mode(True)
        self._update_learning_rate([self.actor.optimizer, self.critic.optimizer])
        for _ in range(gradient_steps):
            self._n_updates += 1
            d = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)
            self.critic_step(d)
            q = self.critic.q1_forward(d.observations, self.actor(d.observations))
            idx = th.as_tensor(self._demo_rng.integers(len(self.demo_observations),
                                                       size=batch_size))
            bc = F.mse_loss(self.actor(self.demo_observations[idx]), self.demo_actions[idx])
            actor_loss = -self.bc_alpha * q.mean() / q.abs().mean().detach() + bc
            self.actor.optimizer.zero_grad()
            actor_loss.backward()
            self.actor.optimizer.step()
            polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
            polyak_update(self.actor.parameters(), self.actor_target.parameters(), self.tau)

    def _setup_model(self) -> None:
        super()._setup_model()
        self.actor_lr_schedule = FloatSchedule(self.actor_learning_rate)
        self.critic_lr_schedule = FloatSchedule(self.critic_learning_rate)
        self._apply_rates()

    def _apply_rates(self) -> tuple[float, float]:
        progress = self._current_progress_remaining
        actor_lr = self.actor_lr_schedule(progress)
        critic_lr = self.critic_lr_schedule(progress)
        update_learning_rate(self.actor.optimizer, actor_lr)
        update_learning_rate(self.critic.optimizer, critic_lr)
        return actor_lr, critic_lr

    def _update_learning_rate(self, optimizers: list[th.optim.Optimizer] | th.optim.Optimizer
                              ) -> None:
        """Give the actor's and the critic's optimizer each its own current rate."""
        optimizers = optimizers if isinstance(optimizers, list) else [optimizers]
        known = (self.actor.optimizer, self.critic.optimizer)
        for opt in optimizers:
            if not any(opt is k for k in known):
                raise ValueError("TwoRateDDPG only schedules the actor's and the critic's "
                                 "optimizers")
        actor_lr, critic_lr = self._apply_rates()
        self.logger.record("train/actor_learning_rate", actor_lr)
        self.logger.record("train/critic_learning_rate", critic_lr)

    def learning_rates(self) -> dict[str, float]:
        """The rates the optimizers hold now: {"actor": .., "critic": ..}."""
        return {
            "actor": self.actor.optimizer.param_groups[0]["lr"],
            "critic": self.critic.optimizer.param_groups[0]["lr"],
        }
