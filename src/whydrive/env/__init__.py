"""gymnasium environments: `whydrive/Town01-v0`, `whydrive/Town02-v0`, `whydrive/Town-v0`.

`whydrive/Town-v0` takes `town=` (a town JSON file or `generated:SEED[:COLSxROWS]`).
Importing `whydrive.env` registers them.
"""

import gymnasium as gym

from whydrive.env.town_env import TownDriveEnv

__all__ = ["TownDriveEnv", "register_envs"]


def register_envs() -> None:
    specs = {"whydrive/Town01-v0": {"town": "town01"}, "whydrive/Town02-v0": {"town": "town02"},
             "whydrive/Town-v0": {}}
    for env_id, kwargs in specs.items():
        if env_id not in gym.registry:
            gym.register(env_id, entry_point="whydrive.env.town_env:TownDriveEnv", kwargs=kwargs)


register_envs()
