"""A trained DDPG agent as a driver: obs -> action, with the observation scaling it learned with.

`load_agent_policy(model_dir)` returns a `make_policy(env_config) -> (policy, reset)` for
`evaluate_driver`. The agent was trained acting every `action_repeat` physics ticks (10 Hz); in
an env with a smaller action repeat (the default EnvConfig acts every tick, 30 Hz) the driver
holds each of its actions for the matching number of calls, so it drives exactly as it was
trained at any action repeat that divides its own.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch as th

from whydrive.agent.ddpg import TwoRateDDPG
from whydrive.agent.train import MODEL_ZIP, agent_config_from_json, read_agent_json
from whydrive.agent.wrappers import ObservationScaling
from whydrive.config import EnvConfig, from_dict

Policy = Callable[[np.ndarray], np.ndarray]

MUST_MATCH = ("dt_s", "max_steer_rad", "max_accel_mps2", "max_brake_mps2", "max_speed_mps",
              "n_waypoints", "waypoint_spacing_m")
"""EnvConfig fields that define the observation or the car's response to an action: a driver
is refused in an env that differs from its training env in any of them."""


class AgentDriver:
    """The trained actor of a model directory (`train_agent` or `export_agent` output)."""

    def __init__(self, model_dir: str | Path, env_config: EnvConfig | None = None) -> None:
        model_dir = Path(model_dir)
        meta = read_agent_json(model_dir)
        self.model_dir = model_dir
        self.config = agent_config_from_json(meta, str(model_dir / "agent.json"))
        self.train_env_config = from_dict(EnvConfig, meta["env_config"],
                                          where=f"{model_dir / 'agent.json'}: env_config")
        self.scaling = from_dict(ObservationScaling, meta["observation_scaling"],
                                 where=f"{model_dir / 'agent.json'}: observation_scaling")
        # buffer_size=1: a driver needs no replay buffer.
        model = TwoRateDDPG.load(model_dir / MODEL_ZIP, device="cpu", buffer_size=1)
        self.actor = model.actor.eval()
        self._divisors = th.as_tensor(self.scaling.divisors())
        self.env_config = env_config or self.train_env_config
        self.hold = self._hold_for(self.env_config)
        self._held: np.ndarray | None = None
        self._age = 0

    def _hold_for(self, env_config: EnvConfig) -> int:
        train = self.train_env_config
        for name in MUST_MATCH:
            if getattr(env_config, name) != getattr(train, name):
                raise ValueError(f"{self.model_dir}: the agent was trained with EnvConfig."
                                 f"{name}={getattr(train, name)!r}, the env has "
                                 f"{getattr(env_config, name)!r}")
        if train.action_repeat % env_config.action_repeat:
            raise ValueError(f"{self.model_dir}: the agent acts every {train.action_repeat} "
                             f"ticks; EnvConfig.action_repeat={env_config.action_repeat} does "
                             f"not divide it")
        return train.action_repeat // env_config.action_repeat

    def for_env(self, env_config: EnvConfig) -> AgentDriver:
        """A driver sharing these weights, for an env with `env_config`."""
        driver = copy.copy(self)
        driver.env_config = env_config
        driver.hold = driver._hold_for(env_config)
        driver.reset()
        return driver

    def reset(self) -> None:
        """Forget the held action (call at every episode start)."""
        self._held = None
        self._age = 0

    def action(self, obs: np.ndarray) -> np.ndarray:
        """The actor's action for a raw (unscaled) observation, without holding."""
        x = th.as_tensor(np.asarray(obs, dtype=np.float32)) / self._divisors
        with th.no_grad():
            return self.actor(x[None]).numpy()[0].astype(np.float32)

    def act(self, obs: np.ndarray) -> np.ndarray:
        """obs -> action; a new action every `hold` calls, the held one in between."""
        if self._held is None or self._age >= self.hold:
            self._held = self.action(obs)
            self._age = 0
        self._age += 1
        return self._held.copy()


def load_agent_policy(model_dir: str | Path
                      ) -> Callable[[EnvConfig], tuple[Policy, Callable[[], None]]]:
    """`make_policy(env_config) -> (policy, reset)` for `evaluate_driver`, from a model
    directory. The weights are read once; each `make_policy` call gets its own driver state."""
    first = AgentDriver(model_dir)

    def make_policy(env_config: EnvConfig) -> tuple[Policy, Callable[[], None]]:
        driver = first.for_env(env_config)
        return driver.act, driver.reset

    return make_policy
