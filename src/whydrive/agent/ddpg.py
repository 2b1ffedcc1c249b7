"""DDPG with separate actor and critic learning rates (PAPER.md section 1, Table II).

The paper trains the actor at 1e-4 and the critic at 1e-3. Stable-Baselines3's DDPG has one
`learning_rate` schedule, and `TD3.train` re-applies it to *both* optimizers at every call
(`_update_learning_rate([actor.optimizer, critic.optimizer])`), so setting an optimizer's rate
by hand once would be undone at the first gradient step. `TwoRateDDPG` keeps a schedule per
network and overrides `_update_learning_rate` to give each optimizer its own; everything else
(the update rule, target networks, replay buffer) is SB3's DDPG unchanged.

With demonstrations (`set_demonstrations`) the actor's loss gains a behaviour-cloning term,
TD3+BC's (Fujimoto and Gu 2021): -alpha Q(s, mu(s)) / mean|Q| on the replay batch plus the
squared error of mu on a batch of the demonstrations, alpha 2.5. The demonstrations may
grow while the agent learns (`add_demonstration`: DAgger, Ross et al. 2011, the expert's
action on each state the agent reaches). Without it, an actor fitted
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


class Demonstrations:
    """(Scaled) observations and the expert's actions there, for the BC term; grows as
    DAgger adds the states the agent reaches (`add`), by doubling its arrays."""

    def __init__(self, observations: np.ndarray, actions: np.ndarray) -> None:
        if len(observations) != len(actions) or not len(observations):
            raise ValueError(f"demonstrations need as many actions as observations, and some: "
                             f"got {len(observations)} and {len(actions)}")
        self._obs = th.as_tensor(np.asarray(observations, dtype=np.float32)).clone()
        self._act = th.as_tensor(np.asarray(actions, dtype=np.float32)).clone()
        self.n = len(observations)

    def __len__(self) -> int:
        return self.n

    def add(self, observation: np.ndarray, action: np.ndarray) -> None:
        if self.n == len(self._obs):
            self._obs = th.cat([self._obs, th.empty_like(self._obs)])
            self._act = th.cat([self._act, th.empty_like(self._act)])
        self._obs[self.n] = th.as_tensor(observation)
        self._act[self.n] = th.as_tensor(action)
        self.n += 1

    def sample(self, batch: int, rng: np.random.Generator) -> tuple[th.Tensor, th.Tensor]:
        idx = th.as_tensor(rng.integers(self.n, size=batch))
        return self._obs[idx], self._act[idx]

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(observations, actions) as numpy arrays, for saving."""
        return self._obs[: self.n].numpy(), self._act[: self.n].numpy()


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

    demos: Demonstrations | None = None
    bc_alpha: float = 2.5

    def set_demonstrations(self, observations: np.ndarray, actions: np.ndarray,
                           alpha: float = 2.5, seed: int = 0) -> None:
        """Keep the actor near these (scaled) observations' actions while it learns."""
        self.demos = Demonstrations(observations, actions)
        self.bc_alpha = alpha
        self._demo_rng = np.random.default_rng(seed)

    def add_demonstration(self, observation: np.ndarray, action: np.ndarray) -> None:
        """One more (scaled observation, expert action) pair for the BC term (DAgger's
        relabelling of the states the agent itself reaches)."""
        if self.demos is None:
            raise RuntimeError("add_demonstration needs set_demonstrations first")
        self.demos.add(observation, action)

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
        if self.demos is None:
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
            demo_obs, demo_act = self.demos.sample(batch_size, self._demo_rng)
            bc = F.mse_loss(self.actor(demo_obs), demo_act)
            actor_loss = -self.bc_alpha * q.mean() / q.abs().mean().detach() + bc
            self.actor.optimizer.zero_grad()
            actor_loss.backward()
            self.actor.optimizer.step()
            polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
            polyak_update(self.actor.parameters(), self.actor_target.parameters(), self.tau)

    def _excluded_save_params(self) -> list[str]:
        # The demonstrations live in their own file (the run's demonstrations.npz; DAgger's
        # grow to hundreds of MB): a saved model is its networks and optimizers.
        return [*super()._excluded_save_params(), "demos", "_demo_rng"]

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
