"""Gymnasium wrappers the agent learns through: observation scaling and reward scaling.

Neither is in the paper, which feeds the raw state and reward to DDPG; both are needed for
DDPG with small networks to learn in 500 episodes here (see train.py's module docstring).

- `ObservationScale`: each component of the paper's observation divided by a fixed scale, so
  that all lie within about +-1: speed by the top speed, the lateral offset by the departure
  limit (half a lane), the heading error by pi/4, waypoint x by the waypoints' reach ahead,
  waypoint y by `WAYPOINT_Y_SCALE_M`. The scales are fixed numbers (not running statistics),
  saved with the agent, so that the trained policy scales its input in exactly the same way
  (policy.py reuses `ObservationScaling`).
- `RewardScale`: the paper's per-tick reward |v cos phi| - |v sin phi| - |v||d| multiplied by
  `scale`, while the -200 / +100 terminal rewards are kept as they are. The agent uses
  1 / action_repeat: a step that holds its action for 3 ticks earns the mean of their
  rewards, the paper's reward once per decision, so that per decision a departure weighs
  against driving as it does when the agent decides every tick.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from whydrive.config import EnvConfig
from whydrive.env.town_env import COLLISION_REWARD, DEPARTURE_REWARD, GOAL_REWARD

HEADING_SCALE_RAD = math.pi / 4
"""Heading error that maps to 1."""
WAYPOINT_Y_SCALE_M = 15.0
"""Lateral waypoint offset that maps to 1 (the last of 15 waypoints in a 90-degree turn of a
town road lies ~30 m to the side, a waypoint in a straight lane within a metre)."""

TERMINAL_REWARD = {"departure": DEPARTURE_REWARD, "collision": COLLISION_REWARD,
                   "goal": GOAL_REWARD, "red_light": COLLISION_REWARD}


@dataclass(frozen=True)
class ObservationScaling:
    """Divisors for (v, d, phi, x0, y0, x1, y1, ...): speed (m/s), offset (m), heading (rad),
    waypoint x and y (m)."""

    speed_mps: float
    offset_m: float
    heading_rad: float
    waypoint_x_m: float
    waypoint_y_m: float
    n_waypoints: int
    n_hazard: int = 0
    """In traffic: the hazard features after the waypoints (`whydrive.env.hazards`), already
    scaled to [-1, 1] by the env (divisor 1)."""

    @classmethod
    def for_env(cls, config: EnvConfig) -> ObservationScaling:
        from whydrive.env.hazards import N_HAZARD

        return cls(speed_mps=config.max_speed_mps, offset_m=config.departure_offset_m,
                   heading_rad=HEADING_SCALE_RAD,
                   waypoint_x_m=config.n_waypoints * config.waypoint_spacing_m,
                   waypoint_y_m=WAYPOINT_Y_SCALE_M, n_waypoints=config.n_waypoints,
                   n_hazard=N_HAZARD if config.has_traffic else 0)

    @property
    def size(self) -> int:
        return 3 + 2 * self.n_waypoints + self.n_hazard

    def divisors(self) -> np.ndarray:
        head = [self.speed_mps, self.offset_m, self.heading_rad]
        wp = [self.waypoint_x_m, self.waypoint_y_m] * self.n_waypoints
        return np.array(head + wp + [1.0] * self.n_hazard, dtype=np.float32)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """The scaled observation (float32, same shape; works on a batch too)."""
        return (np.asarray(obs, dtype=np.float32) / self.divisors()).astype(np.float32)


class ObservationScale(gym.ObservationWrapper):
    """Scale `TownDriveEnv` observations to about +-1 with fixed `ObservationScaling`."""

    def __init__(self, env: gym.Env, scaling: ObservationScaling) -> None:
        super().__init__(env)
        n = env.observation_space.shape[0]
        if n != scaling.size:
            raise ValueError(f"ObservationScale: the env observes {n} numbers, the scaling "
                             f"expects {scaling.size} (3 + 2 x n_waypoints + n_hazard)")
        self.scaling = scaling
        div = scaling.divisors()
        space = env.observation_space
        self.observation_space = gym.spaces.Box(space.low / div, space.high / div,
                                                dtype=np.float32)

    def observation(self, observation: np.ndarray) -> np.ndarray:
        return self.scaling(observation)


class RewardScale(gym.Wrapper):
    """Multiply the per-tick shaping reward by `scale`, keep the terminal rewards.

    The env returns, per step, the sum over its `action_repeat` ticks; on the step that ends
    the episode that sum holds the terminal reward (its tick earns no shaping reward), which
    `info["outcome"]` names, so it is taken out before scaling and added back after.
    `info["paper_reward"]` carries the unscaled step reward.
    """

    def __init__(self, env: gym.Env, scale: float) -> None:
        super().__init__(env)
        if not scale > 0:
            raise ValueError(f"RewardScale: scale must be positive, got {scale}")
        self.scale = float(scale)

    def step(self, action: Any):
        obs, reward, terminated, truncated, info = self.env.step(action)
        terminal = TERMINAL_REWARD.get(info.get("outcome", "running"), 0.0) if terminated else 0.0
        info["paper_reward"] = float(reward)
        scaled = (float(reward) - terminal) * self.scale + terminal
        return obs, scaled, terminated, truncated, info

