"""The expert driver: pure pursuit on the route's waypoints and a speed PID.

It reads only the observation (the paper's state: speed and the waypoints in the car's
frame), like the learned agent, so both are evaluated and recorded the same way. The speed
target comes from the curvature of the waypoints ahead, slowing early enough (at
`decel_mps2`) to take each curve at `lateral_accel_mps2`.

In traffic the observation also carries the hazard features (`whydrive.env.hazards`), and
the expert reads those too (still nothing else):
  - it steers by pure pursuit of a point on the lane centre's tangent, from the offset d
    and heading error phi (`_steer_tangent`), which keeps it within centimetres of the
    lane centre: pursuit of the curved waypoints cuts corners by up to a metre;
  - it keeps under the speed limit (by `limit_margin_mps`);
  - it stops `stop_gap_m` before the stop line at red, and at yellow when it can still stop
    there braking at most `yellow_decel_mps2` (else it goes on through: the yellow lasts
    3 s and the all-red 1 s, time enough to clear the junction);
  - it follows the lead car at Krauss's safe speed (`headway_s`, `car_gap_m`), stopping
    behind it when it stands, and at the stop line when the queue ends less than `box_m`
    beyond it (not to block the junction);
  - it waits for a pedestrian walking across or into its path;
  - it never stops with its body on a zebra crossing it has not yet entered: the stop
    moves to before the zebra (SUMO's pedestrians walk on at their walk signal, into
    whatever stands there);
  - it stops `ped_gap_m` short of a pedestrian standing in its path until they leave it
    (at the stop line when they are beyond one, and before a bend rather than in it: the
    bicycle's body stands yawed in a bend, its corners over the curb's corner); someone
    standing beside the path it passes at a walking pace, swinging up to `wide_m` out
    round someone at the inside corner of a turn (not into the oncoming lane's cars);
  - it passes a parked car that leaves its lane clear, edging up to `nudge_m` away from it
    inside its lane, and waits behind one that does not.
Stops brake at `decel_mps2` along a speed profile that ends at the stop point, far below
the 4.5 m/s^2 that SUMO's cars behind can match; only a hazard that appears closer than
the profile allows (someone stepping out) brakes harder, as hard as it takes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from whydrive.agent.causes import state_size
from whydrive.config import EnvConfig
from whydrive.env.hazards import (
    CLEARANCE_SCALE_M,
    EGO_HALF_WIDTH_M,
    LEAD_RANGE_M,
    LIGHT_RANGE_M,
    N_HAZARD,
    PARKED_RANGE_M,
    PED_LATERAL_SCALE_M,
    PED_RANGE_M,
    PED_SPEED_SCALE_MPS,
    PEDESTRIAN_HALF_M,
    SPEED_SCALE_MPS,
    ZEBRA_RANGE_M,
    body_sweep,
)

CAR_LENGTH_M = 5.0  # highway-env's Vehicle.LENGTH: the bicycle model turns about its middle
_ONCOMING_CLEAR_M = 2.35  # 0.17 m short of a 1.95 m wide car in the middle of the oncoming lane
_BEND_KAPPA = 0.04  # 1/m (25 m radius): in tighter bends the body yaws 6 degrees and more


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
    # In traffic (the hazard features):
    limit_margin_mps: float = 0.4
    stop_gap_m: float = 1.0
    yellow_decel_mps2: float = 3.0
    headway_s: float = 1.0
    car_gap_m: float = 2.5
    ped_gap_m: float = 3.0
    parked_gap_m: float = 2.5
    pass_clearance_m: float = 0.1
    """A parked car leaving at least the ego's half width plus this is passed."""
    nudge_m: float = 0.6
    """At most this far left of the lane centre (the car's left flank stays 0.15 m inside
    its lane)."""
    parked_margin_m: float = 0.35
    """Passing a parked car, this between the swept body and its flank where the lane
    allows."""
    ped_pass_m: float = 0.2
    """A pedestrian beside the path, this far outside the ego's flank and not walking
    into the path, is passed at `ped_pass_speed_mps` rather than waited for."""
    ped_pass_speed_mps: float = 3.0
    wide_m: float = 0.8
    """Rounding someone who stands at the inside corner of a turn, at most this far out
    from the lane centre (else it waits)."""
    box_m: float = 25.0
    """A queue ending less than this beyond a stop line is waited for at the line (a
    junction and its far zebra, and the car's length)."""
    zebra_gap_m: float = 0.5
    round_from_m: float = 10.0
    """Swinging out from this far before them (at a walking pace the car is out by then)."""
    round_on_m: float = 7.0
    """And on round for this far after last seeing them (the car's length and a margin)."""
    tangent_gain: float = 1.0
    """Lateral control in traffic (1/s): the offset closes at about this rate."""


class ExpertDriver:
    """obs -> action for `TownDriveEnv` observations."""

    def __init__(self, env_config: EnvConfig | None = None,
                 config: ExpertConfig | None = None) -> None:
        self.env_config = env_config or EnvConfig()
        self.config = config or ExpertConfig()
        self._integral = 0.0
        self._yellow: str | None = None
        self._round_m = 0.0  # metres still to go rounding a pedestrian, by _round_nudge
        self._round_nudge = 0.0

    def reset(self) -> None:
        self._integral = 0.0
        self._yellow = None
        self._round_m = 0.0
        self._round_nudge = 0.0

    @staticmethod
    def _signed_curvature(wp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`_curvature` with its sign: left positive."""
        pts = np.vstack([[0.0, 0.0], wp])
        a, b, c = pts[:-2], pts[1:-1], pts[2:]
        ab, bc, ca = b - a, c - b, a - c
        cross = ab[:, 0] * bc[:, 1] - ab[:, 1] * bc[:, 0]
        norms = (np.linalg.norm(ab, axis=1) * np.linalg.norm(bc, axis=1)
                 * np.linalg.norm(ca, axis=1))
        kappa = np.where(norms > 1e-9, 2.0 * cross / np.maximum(norms, 1e-9), 0.0)
        dist = np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))[:-1]
        return kappa, dist

    @staticmethod
    def _curvature(wp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """|curvature| (1/m) at each waypoint but the last (the circle through it and its
        neighbours; the car stands before the first), and the distance to it (m)."""
        pts = np.vstack([[0.0, 0.0], wp])
        a, b, c = pts[:-2], pts[1:-1], pts[2:]
        ab, bc, ca = b - a, c - b, a - c
        cross = np.abs(ab[:, 0] * bc[:, 1] - ab[:, 1] * bc[:, 0])
        norms = (np.linalg.norm(ab, axis=1) * np.linalg.norm(bc, axis=1)
                 * np.linalg.norm(ca, axis=1))
        kappa = np.where(norms > 1e-9, 2.0 * cross / np.maximum(norms, 1e-9), 0.0)
        dist = np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))[:-1]
        return kappa, dist

    def target_speed(self, wp: np.ndarray, cruise: float | None = None) -> float:
        cfg = self.config
        kappa, dist = self._curvature(wp)
        v_curve = np.sqrt(cfg.lateral_accel_mps2 / np.maximum(kappa, 1e-4))
        v_allowed = np.sqrt(v_curve ** 2 + 2.0 * cfg.decel_mps2 * np.maximum(dist - 2.0, 0.0))
        cruise = cfg.cruise_speed_mps if cruise is None else cruise
        return float(min(cruise, v_allowed.min()))

    def act(self, obs: np.ndarray) -> np.ndarray:
        cfg, ecfg = self.config, self.env_config
        if len(obs) > state_size(self.env_config):
            return self._act_in_traffic(obs)
        v = float(obs[0])
        wp = np.asarray(obs[3:], dtype=np.float64).reshape(-1, 2)
        steer = self._steer(wp, v)
        err = self.target_speed(wp) - v
        dt = ecfg.dt_s * ecfg.action_repeat
        self._integral = float(np.clip(self._integral + err * dt, -5.0, 5.0))
        accel = cfg.kp * err + cfg.ki * self._integral
        throttle = accel / (ecfg.max_accel_mps2 if accel >= 0 else ecfg.max_brake_mps2)
        return np.array([steer, float(np.clip(throttle, -1.0, 1.0))], dtype=np.float32)

    def _steer(self, wp: np.ndarray, v: float) -> float:
        cfg = self.config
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
        return float(np.clip(delta / self.env_config.max_steer_rad, -1.0, 1.0))

    # ---- in traffic ---------------------------------------------------------------------

    def _ped_stop(self, ped_dist: float, hz: np.ndarray, wp: np.ndarray) -> float:
        """Where the front bumper waits for a pedestrian `ped_dist` ahead."""
        cfg = self.config
        stop = ped_dist - cfg.ped_gap_m
        if hz[3] > 0.5 and ped_dist > hz[4] * LIGHT_RANGE_M:
            # Beyond a stop line: wait at the line, out of the junction and off its zebras,
            # where people walk once the light turns red.
            stop = min(stop, hz[4] * LIGHT_RANGE_M - cfg.stop_gap_m)
        # Waiting in a turn, the body stands yawed across the corner where people walk:
        # wait before the bend instead, while not in it yet.
        kappa, dist = self._curvature(wp)
        bends = np.flatnonzero((kappa > _BEND_KAPPA) & (dist < ped_dist + 2.5))
        if len(bends) and kappa[0] <= _BEND_KAPPA:
            stop = min(stop, dist[bends[0]] - 2.0 * CAR_LENGTH_M / 2)
        return stop

    def _steer_tangent(self, d: float, phi: float, v: float) -> float:
        """Pure pursuit of a point `v / tangent_gain` ahead on the lane centre's tangent
        line, from the observation's offset d and heading error phi. The bicycle's slip
        angle turns its velocity at once, so the velocity is aimed at the point and the
        heading follows: the car keeps within centimetres of the lane centre, where pursuit
        on the curved waypoints cuts each corner by up to a metre (too close to parked cars
        and to people waiting at the curb of a turn)."""
        theta = -math.atan(self.config.tangent_gain * d / max(v, 1.0))
        lock = math.atan(0.5 * math.tan(self.env_config.max_steer_rad))  # slip at full lock
        beta = min(max(theta - phi, -lock), lock)
        delta = math.atan(2.0 * math.tan(beta))
        return float(np.clip(delta / self.env_config.max_steer_rad, -1.0, 1.0))

    def _act_in_traffic(self, obs: np.ndarray) -> np.ndarray:
        cfg, ecfg = self.config, self.env_config
        m = state_size(self.env_config)
        hz = np.asarray(obs[m:m + N_HAZARD], dtype=np.float64)
        v = float(obs[0])
        wp = np.asarray(obs[3:m], dtype=np.float64).reshape(-1, 2)
        limit = hz[15] * SPEED_SCALE_MPS
        cruise = min(cfg.cruise_speed_mps, limit - cfg.limit_margin_mps)
        target = self.target_speed(wp, cruise)
        stops = []  # distances from the front bumper to where it must stand
        if hz[0] > 0.5:
            gap = hz[1] * LEAD_RANGE_M - cfg.car_gap_m
            v_lead = max(v + hz[2] * SPEED_SCALE_MPS, 0.0)
            if v_lead < 0.5:
                stops.append(gap)
            line = hz[4] * LIGHT_RANGE_M
            if (v_lead < 1.0 and hz[3] > 0.5 and line >= cfg.stop_gap_m
                    and line <= hz[1] * LEAD_RANGE_M < line + cfg.box_m + cfg.car_gap_m):
                # A queue beyond the stop line: wait at the line rather than stand in the
                # junction, where crossing traffic and people walk when the light turns.
                # (Only beyond it: a car creeping up to the line ahead is followed.)
                stops.append(line - cfg.stop_gap_m)
            else:
                # Krauss: the speed from which the ego still stops behind the lead car
                # should it brake as hard as the ego does.
                b, tau = cfg.decel_mps2, cfg.headway_s
                vbar = (v + v_lead) / 2
                target = min(target, max(v_lead + (gap - v_lead * tau) / (vbar / b + tau),
                                         0.0))
        if hz[3] > 0.5:
            d_line = hz[4] * LIGHT_RANGE_M - cfg.stop_gap_m
            if hz[7] > 0.5:
                self._yellow = None
                stops.append(d_line)
            elif hz[6] > 0.5:
                # Decided once per yellow: stop where it still can, else clear the junction.
                if self._yellow is None:
                    # A car crawling up to the line stops at it rather than start across.
                    can = v < 1.0 or (d_line > 0
                                      and v * v / (2 * d_line) <= cfg.yellow_decel_mps2)
                    self._yellow = "stop" if can else "go"
                if self._yellow == "stop":
                    stops.append(d_line)
            else:
                self._yellow = None
        else:
            self._yellow = None
        nudge = 0.0
        if hz[8] > 0.5:
            lat = hz[10] * PED_LATERAL_SCALE_M
            v_lat = hz[11] * PED_SPEED_SCALE_MPS
            towards = -math.copysign(1.0, lat) * v_lat
            ped_dist = hz[9] * PED_RANGE_M
            free = abs(lat) - PEDESTRIAN_HALF_M
            # The body reaches further out in a turn: the sharpest bend up to them.
            signed, dist = self._signed_curvature(wp)
            kappa = np.abs(signed)
            win = np.flatnonzero(dist <= ped_dist + 5.0)
            bend = float(signed[win[np.argmax(kappa[win])]]) if len(win) else 0.0
            left, right = body_sweep(bend)
            reach, away = (left, right) if lat > 0 else (right, left)
            wide = reach + cfg.ped_pass_m - free  # how far out to swing to pass them
            # Swinging out, the far side of the body reaches further: to the left, not
            # into a car standing in the oncoming lane; to the right, not off the lane.
            room = (_ONCOMING_CLEAR_M if lat < 0 else EGO_HALF_WIDTH_M + 0.75) - away
            cap = min(cfg.wide_m, room)
            standing = abs(v_lat) < 0.2
            if wide < 0.0 and towards < 0.2:
                # Beside the path and not stepping into it (someone waiting at the curb):
                # past them at a walking pace.
                target = min(target, cfg.ped_pass_speed_mps)
            elif standing and wide <= cap + (0.1 if self._round_m > 0.0 else 0.0):
                # Someone standing at the inside corner of a turn, clear of the car but not
                # of its body as it turns: round them wide at a walking pace, and once
                # begun, go on round (a few centimetres more as the bend comes nearer
                # would otherwise leave the car stopped in the junction, on its zebra).
                ahead = max(ped_dist - cfg.round_from_m, 0.0)
                target = min(target, math.sqrt(cfg.ped_pass_speed_mps ** 2
                                               + 2.0 * cfg.decel_mps2 * ahead))
                if not ahead:  # swinging out only near them, not down the road before
                    nudge = -math.copysign(min(max(wide, 0.0), max(room, 0.0)), lat)
                    if abs(nudge) >= abs(self._round_nudge) or self._round_m <= 0.0:
                        self._round_nudge = nudge
                    nudge = self._round_nudge
                    self._round_m = cfg.round_on_m
            else:
                stops.append(self._ped_stop(ped_dist, hz, wp))
        if hz[16] > 0.5:
            # Someone walking across the path or into it: wait for them.
            stops.append(self._ped_stop(hz[17] * PED_RANGE_M, hz, wp))
        if not nudge and self._round_m > 0.0:
            # Round on until the body is past them, out of sight behind the front bumper
            # (and stopped, still out of their way).
            target = min(target, cfg.ped_pass_speed_mps)
            nudge = self._round_nudge
        self._round_m -= v * ecfg.dt_s * ecfg.action_repeat
        if hz[12] > 0.5:
            clearance = hz[14] * CLEARANCE_SCALE_M
            gap = hz[13] * PARKED_RANGE_M
            if clearance < EGO_HALF_WIDTH_M + cfg.pass_clearance_m:
                stops.append(gap - cfg.parked_gap_m)
            elif gap < 15.0:
                # Away from it inside the lane (parked cars stand on the right curb), by
                # what the body sweeps: more while it still stands yawed out of a bend
                # (phi) or will in a bend before the parked car's end.
                signed, dist = self._signed_curvature(wp)
                reach = max((body_sweep(float(k))[1] for k in signed[dist <= gap + 6.0]),
                            default=EGO_HALF_WIDTH_M)
                phi = abs(float(obs[2]))
                need = max(reach,
                           EGO_HALF_WIDTH_M * math.cos(phi) + CAR_LENGTH_M / 2 * math.sin(phi))
                nudge = max(nudge, min(max(need + cfg.parked_margin_m - clearance, 0.0),
                                       cfg.nudge_m))
        steer = self._steer_tangent(float(obs[1]) - nudge, float(obs[2]), v)
        accel = None
        if stops:
            dist = min(stops)
            if hz[20] > 0.5:
                # Never to stand on a zebra: where the stop would leave the body on one
                # still ahead, stop before it.
                z0, z1 = hz[21] * ZEBRA_RANGE_M, hz[22] * ZEBRA_RANGE_M
                if z0 > cfg.zebra_gap_m and z0 - cfg.zebra_gap_m < dist < (
                        z1 + CAR_LENGTH_M + cfg.zebra_gap_m):
                    dist = z0 - cfg.zebra_gap_m
            v_stop = math.sqrt(2.0 * cfg.decel_mps2 * max(dist, 0.0))
            target = min(target, v_stop)
            if dist <= 0.05:
                accel = -ecfg.max_brake_mps2 if v > 0.05 else -1.0
            elif v >= v_stop:
                # On or above the profile: the deceleration that stops the car at the point.
                accel = -v * v / (2.0 * dist)
        err = target - v
        dt = ecfg.dt_s * ecfg.action_repeat
        if accel is None:
            # Integrating only near the target: no wind-up while the car gathers speed,
            # which would carry it over the limit.
            if abs(err) < 0.5:
                self._integral = float(np.clip(self._integral + err * dt, -5.0, 5.0))
            accel = cfg.kp * err + cfg.ki * self._integral
        else:
            self._integral = min(self._integral, 0.0)
        throttle = accel / (ecfg.max_accel_mps2 if accel >= 0 else ecfg.max_brake_mps2)
        return np.array([steer, float(np.clip(throttle, -1.0, 1.0))], dtype=np.float32)


def expert_policy(env_config: EnvConfig | None = None):
    """`(policy, reset)` of a fresh expert: the `make_policy` shape `evaluate_driver`, the
    recorder and the dashboard take, as `load_agent_policy(dir)` gives for the agent."""
    d = ExpertDriver(env_config)
    return d.act, d.reset
