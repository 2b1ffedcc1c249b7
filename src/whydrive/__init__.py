"""whydrive: explaining what a self-driving car does and why.

Importing the package registers its gymnasium environments (gymnasium's convention), so
`gymnasium.make("whydrive/Town01-v0")` works after `import whydrive`; the registration names
entry points as strings, so nothing heavy is imported here.
"""

__version__ = "0.1.0"


def _register_envs() -> None:
    import gymnasium as gym

    specs = {"whydrive/Town01-v0": {"town": "town01"}, "whydrive/Town02-v0": {"town": "town02"},
             "whydrive/Town-v0": {},
             # The same towns with SUMO's traffic, preset busy (EnvConfig.traffic).
             "whydrive/Town01Traffic-v0": {"town": "town01", "traffic": "busy"},
             "whydrive/Town02Traffic-v0": {"town": "town02", "traffic": "busy"}}
    for env_id, kwargs in specs.items():
        if env_id not in gym.registry:
            gym.register(env_id, entry_point="whydrive.env.town_env:TownDriveEnv", kwargs=kwargs)


_register_envs()
