"""The driving environment: the paper's state, action and reward in a whydrive town.

Observation (float32, physical units, PAPER.md section 1): (v, d, phi) followed by the
route's `n_waypoints` waypoints in the car's frame, (x0, y0, x1, y1, ...):
  v    speed (m/s), d lateral offset from the lane centre (m, left positive),
  phi  heading error relative to the lane direction (rad).
Action: Box(-1, 1, (2,)): steering (+ is left) and throttle (+) / brake (-).
Reward per physics tick: |v cos phi| - |v sin phi| - |v| |d|; -200 on a road departure or
collision, +100 at the goal; the episode ends on either, or is truncated at a time limit.

The physics runs at 30 Hz. With `action_repeat` k an env step holds the action for k ticks
and returns the sum of their rewards.

Traffic (`EnvConfig.traffic` other than "none"; "none" is the static town above, bit for
bit): SUMO's cars, parked cars, pedestrians and traffic lights (`whydrive.world.traffic`),
created afresh at every reset from a seed the env's generator draws, clear of the ego's
start. Then:
  - the observation has `hazards.N_HAZARD` more values after the waypoints (layout in
    `whydrive.env.hazards`): lead car, stop line and light, pedestrian, parked car, limit;
  - overlapping a car, parked car or pedestrian (oriented footprints) is a collision:
    -200 and the end, `info["collision_with"]` names the class;
  - crossing a stop line on red is a violation: counted, and `red_light_penalty` off the
    reward; the episode goes on;
  - over the speed limit (`speed_limit_kmh`, 30 km/h) each tick costs `speeding_penalty`
    per m/s over;
  - the tyres hold at most `tyre_lateral_accel_mps2`: steering that asks for more is cut
    to it in the vehicle model (a hard cap, so that nothing takes a junction at 14 m/s;
    the car runs wide instead and leaves the road);
  - the time limit grows by `light_wait_s` for each signalised stop line on the route.
`info` adds every actor in the car's frame, the next stop line and its light, the hazards
in metres, and the episode's violations so far.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import gymnasium as gym
import numpy as np
from highway_env.road.road import Road

from whydrive.config import EnvConfig
from whydrive.env.ground_truth import PropIndex
from whydrive.env.hazards import (
    EGO_HALF_LENGTH_M,
    HAZARD_HIGH,
    HAZARD_LOW,
    RouteHazards,
)
from whydrive.world.maneuver import Maneuver
from whydrive.world.route import Route
from whydrive.world.town import Town
from whydrive.world.transforms import to_car_frame_2d
from whydrive.world.vehicle import EgoCar

DEPARTURE_REWARD = -200.0
COLLISION_REWARD = -200.0
GOAL_REWARD = 100.0
GOAL_TOLERANCE_M = 1.0
BRANCHES = ("straight", "left", "right")
KEEP_CLEAR_M = 20.0
"""In traffic, no car (moving or parked) starts within this of the ego's start."""
START_CLEAR_M = 15.0
"""In traffic a route starts at least this far past a junction and before the next one."""
STOPPED_MPS = 0.1
"""Below this speed the car counts as stopped (`time_stopped_s`)."""


class TownDriveEnv(gym.Env):
    """Drive a random A* route (seeded) through a town, from the paper's state vector."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, town: str | Town = "town01", config: EnvConfig | None = None,
                 render_mode: str | None = None, traffic: str | None = None) -> None:
        """`traffic` (a preset name), when given, replaces `config.traffic`."""
        self.town = town if isinstance(town, Town) else Town.named(town)
        self.config = config or EnvConfig()
        if traffic is not None:
            self.config = dataclasses.replace(self.config, traffic=traffic)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode {render_mode!r} is not supported; expected one of "
                             f"{self.metadata['render_modes']}")
        self.render_mode = render_mode
        n = self.config.n_waypoints
        reach = n * self.config.waypoint_spacing_m + 10.0
        low = np.array([0.0, -5.0, -math.pi] + [-reach] * 2 * n, dtype=np.float32)
        high = np.array([self.config.max_speed_mps, 5.0, math.pi] + [reach] * 2 * n,
                        dtype=np.float32)
        self._traffic_cfg = self.config.traffic_config if self.config.has_traffic else None
        if self._traffic_cfg is not None:
            low = np.concatenate([low, HAZARD_LOW])
            high = np.concatenate([high, HAZARD_HIGH])
        state_space = gym.spaces.Box(low, high, dtype=np.float32)
        self.observation_space = state_space
        if self.config.observe_camera:
            h, w = self.config.camera_height, self.config.camera_width
            self.observation_space = gym.spaces.Dict({
                "state": state_space,
                "camera": gym.spaces.Box(0, 255, (h, w, 3), dtype=np.uint8)})
        self._camera = None
        self._frame: np.ndarray | None = None
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.road = Road(network=self.town.network, vehicles=[], road_objects=[],
                         record_history=False)
        self.props = PropIndex(self.town)
        self.route: Route | None = None
        self.car: EgoCar | None = None
        self._obs = np.zeros(len(low), dtype=np.float32)
        self._wp = np.zeros(2 * n)
        self.traffic = None
        self.hazards: RouteHazards | None = None
        self._backend = self.config.traffic_backend
        self.speed_limit_mps = self.config.speed_limit_kmh / 3.6

    # ---- gymnasium API ------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        cfg = self.config
        options = options or {}
        route = options.get("route")
        if route is None:
            route = Route.random(self.town, self.np_random, cfg.route_min_m, cfg.route_max_m)
            if self._traffic_cfg is not None:
                # In traffic the car enters the town mid-block, as SUMO's cars do: not on a
                # junction's far zebra nor just before a stop line, where the lights and
                # the people crossing would not have reckoned with it.
                for _ in range(50):
                    ahead = float(route.junction_ahead_m[0])
                    if route.start_s >= START_CLEAR_M and (ahead < 0 or ahead > START_CLEAR_M):
                        break
                    route = Route.random(self.town, self.np_random, cfg.route_min_m,
                                         cfg.route_max_m)
        self.route = route
        self._sides = self.props.along(route)
        self._points: dict[int, dict[str, Any]] = {}
        speed = float(options.get("speed", self.np_random.uniform(*cfg.start_speed_mps)))
        self.car = EgoCar(self.road, [route.x[0], route.y[0]], float(route.heading[0]), speed)
        self.road.vehicles = [self.car]
        self.i = 0
        self.t = 0.0
        self.steps = 0
        self.time_limit_s = route.length / cfg.time_limit_mean_speed_mps + 20.0
        self._steer = 0.0
        self._throttle = 0.0
        self._d, self._phi = 0.0, 0.0
        self.outcome = "running"
        self.episode_reward = 0.0
        self._frame = None
        if self._traffic_cfg is not None:
            self._reset_traffic(int(self.np_random.integers(2**31 - 1)))
        return self._observe(), self._info()

    def _reset_traffic(self, seed: int) -> None:
        from whydrive.world.traffic import Traffic

        route, car = self.route, self.car
        self._close_traffic()
        x0, y0 = float(route.x[0]), float(route.y[0])
        keep = (x0, y0, KEEP_CLEAR_M)
        backend = "libsumo" if self._backend == "auto" else self._backend
        try:
            self.traffic = Traffic.create(self.town, self._traffic_cfg, seed,
                                          backend=backend, keep_clear=keep)
        except RuntimeError as e:
            if self._backend != "auto" or "one simulation per process" not in str(e):
                raise
            # Another simulation holds this process's libsumo: this env runs SUMO as a
            # subprocess from now on.
            self._backend = "traci"
            self.traffic = Traffic.create(self.town, self._traffic_cfg, seed,
                                          backend="traci", keep_clear=keep)
        # A stop line the car cannot stop for at the start (full brakes) is not its own.
        reach = EGO_HALF_LENGTH_M + car.speed ** 2 / (2 * self.config.max_brake_mps2)
        self.hazards = RouteHazards(route, self.traffic, self.speed_limit_mps, reach)
        self.hazards.read(x0, y0, float(car.heading))
        self.time_limit_s += self.config.light_wait_s * len(self.hazards.stops)
        self.collision_with = "none"
        self.red_light_violations = 0
        self.speed_limit_excess_s = 0.0
        self.time_stopped_s = 0.0
        self.lateral_accel_mps2 = 0.0
        self.max_lateral_accel_mps2 = 0.0
        self._red_light = False
        self._steer_rad = 0.0

    def _close_traffic(self) -> None:
        if self.traffic is not None:
            self.traffic.close()
            self.traffic = None

    def step(self, action):
        cfg = self.config
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        steer = min(max(float(a[0]), -1.0), 1.0)
        throttle = min(max(float(a[1]), -1.0), 1.0)
        self._steer, self._throttle = steer, throttle
        accel = throttle * (cfg.max_accel_mps2 if throttle >= 0 else cfg.max_brake_mps2)
        car, route = self.car, self.route
        if self.traffic is not None:
            return self._step_traffic(steer, accel)
        car.action = {"steering": steer * cfg.max_steer_rad, "acceleration": accel}
        reward = 0.0
        terminated = truncated = False
        for _ in range(cfg.action_repeat):
            x, y, d, phi = self._move()
            v = car.speed
            if abs(d) > cfg.departure_offset_m:
                reward += DEPARTURE_REWARD
                self.outcome, terminated = "departure", True
            elif self.props.collides(x, y, car.heading, self.i, d, self._sides):
                reward += COLLISION_REWARD
                self.outcome, terminated = "collision", True
            elif route.s[self.i] >= route.length - GOAL_TOLERANCE_M:
                reward += GOAL_REWARD
                self.outcome, terminated = "goal", True
            else:
                reward += abs(v * math.cos(phi)) - abs(v * math.sin(phi)) - abs(v) * abs(d)
            if terminated:
                break
            if self.t >= self.time_limit_s:
                self.outcome, truncated = "timeout", True
                break
        self.steps += 1
        self.episode_reward += reward
        return self._observe(), reward, terminated, truncated, self._info()

    def _move(self):
        """One physics tick of the car under its current action, tracked on the route:
        (x, y, d, phi)."""
        cfg, car, route = self.config, self.car, self.route
        car.step(cfg.dt_s)
        if car.speed < 0.0:  # brakes stop the car; they never reverse it
            car.speed = 0.0
        elif car.speed > cfg.max_speed_mps:
            car.speed = cfg.max_speed_mps
        self.t += cfg.dt_s
        x, y = car.position
        self.i = route.track(x, y, self.i)
        d, phi = route.frenet(x, y, car.heading, self.i)
        self._d, self._phi = d, phi
        return x, y, d, phi

    def _step_traffic(self, steer: float, accel: float):
        """`step` with traffic: the static town's loop plus SUMO, the actors and the rules."""
        cfg, car, route, hz, traffic = self.config, self.car, self.route, self.hazards, \
            self.traffic
        dt, limit = cfg.dt_s, self.speed_limit_mps
        half_l = car.LENGTH / 2
        reward = 0.0
        terminated = truncated = False
        self._red_light = False
        for _ in range(cfg.action_repeat):
            delta = steer * cfg.max_steer_rad
            v = car.speed
            # The tyre limit: sin(beta) v^2 / (L/2) is the bicycle's lateral acceleration.
            if v > 1.0:
                cap = cfg.tyre_lateral_accel_mps2 * half_l / (v * v)
                if cap < 1.0:
                    dmax = math.atan(2.0 * math.tan(math.asin(cap)))
                    if abs(delta) > dmax:
                        delta = math.copysign(dmax, delta)
            car.action = {"steering": delta, "acceleration": accel}
            self._steer_rad = delta
            x, y, d, phi = self._move()
            x, y = float(x), float(y)
            heading = math.remainder(float(car.heading), math.tau)
            # The tick turned the car at the speed it began with.
            a_lat = v * v * abs(math.sin(math.atan(0.5 * math.tan(delta)))) / half_l
            v = car.speed
            self.lateral_accel_mps2 = a_lat
            if a_lat > self.max_lateral_accel_mps2:
                self.max_lateral_accel_mps2 = a_lat
            traffic.step(x, y, heading, v)
            hit, red = hz.tick(self.i, x, y, heading)
            if abs(d) > cfg.departure_offset_m:
                reward += DEPARTURE_REWARD
                self.outcome, terminated = "departure", True
            elif self.props.collides(x, y, car.heading, self.i, d, self._sides):
                reward += COLLISION_REWARD
                self.outcome, terminated = "collision", True
                self.collision_with = "prop"
            elif hit is not None:
                reward += COLLISION_REWARD
                self.outcome, terminated = "collision", True
                self.collision_with = hit
            elif route.s[self.i] >= route.length - GOAL_TOLERANCE_M:
                reward += GOAL_REWARD
                self.outcome, terminated = "goal", True
            else:
                reward += abs(v * math.cos(phi)) - abs(v * math.sin(phi)) - abs(v) * abs(d)
            if red:
                self._red_light = True
                self.red_light_violations += 1
                if cfg.red_light_ends_episode and not terminated:
                    reward += COLLISION_REWARD
                    self.outcome, terminated = "red_light", True
                else:
                    reward -= cfg.red_light_penalty
            if v > limit:
                reward -= cfg.speeding_penalty * (v - limit)
                self.speed_limit_excess_s += dt
            elif v < STOPPED_MPS:
                self.time_stopped_s += dt
            if terminated:
                break
            if self.t >= self.time_limit_s:
                self.outcome, truncated = "timeout", True
                break
        self.steps += 1
        self.episode_reward += reward
        return self._observe(), reward, terminated, truncated, self._info()

    # ---- state, observation and ground truth -----------------------------------------------

    def _observe(self) -> np.ndarray:
        car, route, cfg = self.car, self.route, self.config
        idx = route.waypoint_indices(self.i, cfg.n_waypoints, cfg.waypoint_spacing_m)
        x, y = car.position
        to_car_frame_2d(route.x[idx], route.y[idx], x, y, car.heading, self._wp)
        obs = self._obs
        obs[0] = car.speed
        obs[1] = self._d
        obs[2] = self._phi
        if self.hazards is None:
            obs[3:] = self._wp
        else:
            m = 3 + len(self._wp)
            obs[3:m] = self._wp
            self.hazards.features(self.i, float(car.speed), obs[m:])
        if not self.config.observe_camera:
            return obs.copy()
        if self._frame is None or self.steps % self.config.camera_every == 0:
            self._frame = self._render_frame()
        return {"state": obs.copy(), "camera": self._frame}

    def _render_frame(self) -> np.ndarray:
        if self._camera is None:
            from whydrive.sensors.camera import Camera

            cfg = self.config
            self._camera = Camera(self.town, width=cfg.camera_width, height=cfg.camera_height,
                                  appearance=cfg.camera_appearance)
        x, y = self.car.position
        return self._camera.render(float(x), float(y), float(self.car.heading))

    def render(self) -> np.ndarray | None:
        """With render_mode="rgb_array": the first-person camera frame."""
        if self.render_mode != "rgb_array":
            return None
        return self._render_frame()

    def close(self) -> None:
        self._close_traffic()
        if self._camera is not None:
            self._camera.close()
            self._camera = None

    def _route_point(self, i: int) -> dict[str, Any]:
        """The part of `info` that depends on the route point alone (kept per episode: the
        car stays at a point for many ticks)."""
        got = self._points.get(i)
        if got is None:
            route = self.route
            lane = route.lanes[int(route.lane_index[i])]
            branch = int(route.branch_code[i])
            got = self._points[i] = {
                "maneuver": Maneuver.from_code(int(route.maneuver[i])).value,
                "lane": lane.id,
                "element": lane.element,
                "in_junction": bool(route.in_junction[i]),
                "curvature": float(route.curvature[i]),
                "curvature_ahead": route.curvature_ahead(i),
                "junction_distance_m": float(route.junction_ahead_m[i]),
                "junction_branch": BRANCHES[branch] if branch >= 0 else "none",
                "prop_left_m": float(self._sides.left_m[i]),
                "prop_right_m": float(self._sides.right_m[i]),
            }
        return got

    def _info(self) -> dict[str, Any]:
        """The ground truth later stages need, for the route point the car is at."""
        route, car, i = self.route, self.car, self.i
        x, y = car.position
        info = {
            **self._route_point(i),
            "speed_mps": float(car.speed),
            "steering": self._steer,
            "throttle": self._throttle,
            "steering_rad": self._steer * self.config.max_steer_rad,
            "d_m": float(self._d),
            "phi_rad": float(self._phi),
            "in_lane": abs(self._d) + car.WIDTH / 2 <= self.town.lane_width / 2,
            "x": float(x),
            "y": float(y),
            "yaw": float(math.atan2(math.sin(car.heading), math.cos(car.heading))),
            "t_s": self.t,
            "progress_m": float(route.s[i]),
            "route_length_m": route.length,
            "outcome": self.outcome,
            "is_success": self.outcome == "goal",
        }
        if self.hazards is not None:
            info.update(self.hazards.info(i))
            info["steering_rad"] = self._steer_rad  # as the tyres took it
            info["speed_limit_mps"] = self.speed_limit_mps
            info["collision_with"] = self.collision_with
            info["red_light_violation"] = self._red_light
            info["red_light_violations"] = self.red_light_violations
            info["speed_limit_excess_s"] = self.speed_limit_excess_s
            info["time_stopped_s"] = self.time_stopped_s
            info["lateral_accel_mps2"] = self.lateral_accel_mps2
            info["max_lateral_accel_mps2"] = self.max_lateral_accel_mps2
        return info
