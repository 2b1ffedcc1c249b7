"""The expert driver: pure pursuit on the route's waypoints and a speed PID.

It reads only the observation (the paper's state: speed and the waypoints in the car's
frame), like the learned agent, so both are evaluated and recorded the same way. The speed
target comes from the curvature of the waypoints ahead, slowing early enough (at
`decel_mps2`) to take each curve at `lateral_accel_mps2`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from whydrive.config import EnvConfig

CAR_LENGTH_M = 5.0  # highway-env's Vehicle.LENGTH: the bicycle model turns about its middle


@dataclass(frozen=True)
class ExpertConfig:
    cruise_speed_mps: float = 10.0
    lateral_accel_mps2: float = 2.5
    decel_mps2: float = 2.0
    lookahead_min_m: float = 4.0
    lookahead_s: float = 0.6
    """Pure-pursuit look-ahead distance grows with speed: lookahead_min + lookahead_s * v."""
    kp: float = 0.8
    ki: float = 0.1


class ExpertDriver:
    """obs -> action for `TownDriveEnv` observations."""

    def __init__(self, env_config: EnvConfig | None = None,
                 config: ExpertConfig | None = None) -> None:
        self.env_config = env_config or EnvConfig()
        self.config = config or ExpertConfig()
        self._integral = 0.0

    def reset(self) -> None:
        self._integral = 0.0

    def target_speed(self, wp: np.ndarray) -> float:
        cfg = self.config
        pts = np.vstack([[0.0, 0.0], wp])
        a, b, c = pts[:-2], pts[1:-1], pts[2:]
        ab, bc, ca = b - a, c - b, a - c
        cross = np.abs(ab[:, 0] * bc[:, 1] - ab[:, 1] * bc[:, 0])
        norms = (np.linalg.norm(ab, axis=1) * np.linalg.norm(bc, axis=1)
                 * np.linalg.norm(ca, axis=1))
        kappa = np.where(norms > 1e-9, 2.0 * cross / np.maximum(norms, 1e-9), 0.0)
        dist = np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))[:-1]
        v_curve = np.sqrt(cfg.lateral_accel_mps2 / np.maximum(kappa, 1e-4))
        v_allowed = np.sqrt(v_curve ** 2 + 2.0 * cfg.decel_mps2 * np.maximum(dist - 2.0, 0.0))
        return float(min(cfg.cruise_speed_mps, v_allowed.min()))

    def act(self, obs: np.ndarray) -> np.ndarray:
        cfg, ecfg = self.config, self.env_config
        v = float(obs[0])
        wp = np.asarray(obs[3:], dtype=np.float64).reshape(-1, 2)
        # Pure pursuit: the point of the waypoint polyline `ld` metres away.
        ld = cfg.lookahead_min_m + cfg.lookahead_s * v
        pts = np.vstack([[0.0, 0.0], wp])
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        if cum[-1] < 1e-6:
            tx, ty = 1.0, 0.0
        else:
            k = int(np.searchsorted(cum, min(ld, cum[-1]))) if ld < cum[-1] else len(cum) - 1
            k = max(k, 1)
            f = (min(ld, cum[-1]) - cum[k - 1]) / max(seg[k - 1], 1e-9)
            tx, ty = pts[k - 1] + f * (pts[k] - pts[k - 1])
        # The bicycle model moves along heading + beta (slip at its middle), not along its
        # heading, so the pursuit angle is measured from the velocity:
        # 2 sin(beta) / L = 2 sin(alpha - beta) / l, solved for beta in closed form.
        alpha = math.atan2(ty, tx)
        chord = max(math.hypot(tx, ty), 1e-3)
        beta = math.atan2(CAR_LENGTH_M * math.sin(alpha), chord + CAR_LENGTH_M * math.cos(alpha))
        delta = math.atan(2.0 * math.tan(beta))
        steer = float(np.clip(delta / ecfg.max_steer_rad, -1.0, 1.0))
        err = self.target_speed(wp) - v
        dt = ecfg.dt_s * ecfg.action_repeat
        self._integral = float(np.clip(self._integral + err * dt, -5.0, 5.0))
        accel = cfg.kp * err + cfg.ki * self._integral
        throttle = accel / (ecfg.max_accel_mps2 if accel >= 0 else ecfg.max_brake_mps2)
        return np.array([steer, float(np.clip(throttle, -1.0, 1.0))], dtype=np.float32)


def expert_policy(env_config: EnvConfig | None = None):
    """`(policy, reset)` of a fresh expert: the `make_policy` shape `evaluate_driver`, the
    recorder and the dashboard take, as `load_agent_policy(dir)` gives for the agent."""
    d = ExpertDriver(env_config)
    return d.act, d.reset
