"""A trained DDPG agent as a driver: obs -> action, with the observation scaling it learned with.

`load_agent_policy(model_dir)` returns a `make_policy(env_config) -> (policy, reset)` for
`evaluate_driver`. The agent was trained acting every `action_repeat` physics ticks (10 Hz); in
an env with a smaller action repeat (the default EnvConfig acts every tick, 30 Hz) the driver
holds each of its actions for the matching number of calls, so it drives exactly as it was
trained at any action repeat that divides its own.

An agent directory with a `shield.json` (`agent.shield`, written by `whydrive agent shield`)
drives with its safety shield: every command the actor gives, held or new, passes the
shield's emergency-braking check on the observation of that tick. `action` (the probe the
causes by intervention ask) includes it, so a hazard the shield braked for is a cause.
"""

from __future__ import annotations

import copy
import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch as th

from whydrive.agent.ddpg import TwoRateDDPG
from whydrive.agent.shield import ShieldConfig, read_shield, shielded
from whydrive.agent.train import AGENT_JSON, MODEL_ZIP, agent_config_from_json, read_agent_json
from whydrive.agent.wrappers import ObservationScaling
from whydrive.config import EnvConfig, from_dict

Policy = Callable[[np.ndarray], np.ndarray]

EXPECTED = ("expected an agent directory written by `whydrive agent train` (agent.json and "
            "model.zip, such as models/agent-town01)")


def _read_meta(model_dir: Path) -> dict:
    """agent.json, as `read_agent_json` checks it, with every failure a ValueError."""
    path = model_dir / AGENT_JSON
    try:
        meta = read_agent_json(model_dir)
    except FileNotFoundError:
        raise ValueError(f"{model_dir}: no {AGENT_JSON}; {EXPECTED}") from None
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not UTF-8 text; {EXPECTED}") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e}); {EXPECTED}") from None
    except AttributeError:  # valid JSON, but not an object
        raise ValueError(f"{path}: expected a JSON object; {EXPECTED}") from None
    return meta

MUST_MATCH = ("dt_s", "max_steer_rad", "max_accel_mps2", "max_brake_mps2", "max_speed_mps",
              "n_waypoints", "waypoint_spacing_m")
"""EnvConfig fields that define the observation or the car's response to an action: a driver
is refused in an env that differs from its training env in any of them."""


class AgentDriver:
    """The trained actor of a model directory (`train_agent` or `export_agent` output)."""

    def __init__(self, model_dir: str | Path, env_config: EnvConfig | None = None,
                 shield: bool = True) -> None:
        """Anything that is not a loadable agent directory raises ValueError in one sentence
        naming the file. `shield`: drive with the directory's shield (`shield.json`) where
        it has one; False drives the actor alone."""
        model_dir = Path(model_dir)
        if not model_dir.is_dir():
            what = "is a file" if model_dir.exists() else "no such directory"
            raise ValueError(f"{model_dir}: {what}; {EXPECTED}")
        meta = _read_meta(model_dir)
        where = str(model_dir / AGENT_JSON)
        for key in ("config", "env_config", "observation_scaling"):
            if not isinstance(meta.get(key), dict):
                raise ValueError(f"{where}: field {key!r} is missing or not an object; "
                                 f"{EXPECTED}")
        self.model_dir = model_dir
        try:
            self.config = agent_config_from_json(meta, where)
            self.train_env_config = from_dict(EnvConfig, meta["env_config"],
                                              where=f"{where}: env_config")
            self.scaling = from_dict(ObservationScaling, meta["observation_scaling"],
                                     where=f"{where}: observation_scaling")
        except TypeError as e:  # a field of the wrong type, refused by a __post_init__
            raise ValueError(f"{where}: {e}") from None
        zip_path = model_dir / MODEL_ZIP
        if not zip_path.is_file():
            raise ValueError(f"{model_dir}: no {MODEL_ZIP}; {EXPECTED}")
        try:
            # buffer_size=1: a driver needs no replay buffer.
            model = TwoRateDDPG.load(zip_path, device="cpu", buffer_size=1)
        except Exception as e:  # stable-baselines3 and zipfile raise many types for a bad file
            reason = (str(e).splitlines() or [type(e).__name__])[0].strip().split(". ")[0][:120]
            raise ValueError(f"{zip_path}: not a readable agent model ({reason}); "
                             f"{EXPECTED}") from None
        self.actor = model.actor.eval()
        self.shield: ShieldConfig | None = read_shield(model_dir) if shield else None
        self.last_shield: str | None = None
        """The hazard the shield braked for on the last `act` (None: the actor's command
        stood)."""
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
        self.last_shield = None

    def actor_action(self, obs: np.ndarray) -> np.ndarray:
        """The actor's action for a raw (unscaled) observation, without holding or shield.
        An agent trained without traffic, in an env with traffic, is given the paper's state
        alone (the hazard features follow it): it drives blind to the traffic."""
        obs = np.asarray(obs, dtype=np.float32)[:len(self._divisors)]
        x = th.as_tensor(obs) / self._divisors
        with th.no_grad():
            return self.actor(x[None]).numpy()[0].astype(np.float32)

    def _shielded(self, action: np.ndarray, obs: np.ndarray) -> tuple[np.ndarray, str | None]:
        if self.shield is None:
            return action, None
        return shielded(action, np.asarray(obs, dtype=np.float32), self.env_config,
                        self.shield)

    def action(self, obs: np.ndarray) -> np.ndarray:
        """The driver's action for a raw observation without holding: the actor's, through
        the shield where the driver has one. Stateless (the causes' probe)."""
        return self._shielded(self.actor_action(obs), obs)[0]

    def act(self, obs: np.ndarray) -> np.ndarray:
        """obs -> action; the actor decides every `hold` calls and its command is held in
        between; the shield checks every call's command against that call's observation."""
        if self._held is None or self._age >= self.hold:
            self._held = self.actor_action(obs)
            self._age = 0
        self._age += 1
        out, self.last_shield = self._shielded(self._held, obs)
        return np.array(out, dtype=np.float32, copy=True)


def load_agent_policy(model_dir: str | Path, shield: bool = True
                      ) -> Callable[[EnvConfig], tuple[Policy, Callable[[], None]]]:
    """`make_policy(env_config) -> (policy, reset)` for `evaluate_driver`, from a model
    directory (with its shield where it has one, unless `shield` is False). The weights are
    read once; each `make_policy` call gets its own driver state."""
    first = AgentDriver(model_dir, shield=shield)

    def make_policy(env_config: EnvConfig) -> tuple[Policy, Callable[[], None]]:
        driver = first.for_env(env_config)
        return driver.act, driver.reset

    return make_policy
