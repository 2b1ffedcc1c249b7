"""The driving env in traffic: SUMO really runs (libsumo), no mocks.

Each test builds only the traffic it needs (lights alone, one car, a few pedestrians), so
that every SUMO start is cheap; "none" is checked against the static env as it was before
traffic existed.
"""

from __future__ import annotations

import hashlib
import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import whydrive.env  # noqa: F401  (registers the envs)
from whydrive.agent.evaluate import evaluate_driver
from whydrive.agent.expert import ExpertDriver, expert_policy
from whydrive.config import EnvConfig, from_dict, to_dict
from whydrive.env.hazards import HAZARD_ABSENT, HAZARD_FEATURES, N_HAZARD
from whydrive.env.town_env import TownDriveEnv
from whydrive.world.route import Route
from whydrive.world.traffic.config import TrafficConfig

STATE = 33  # the paper's state: (v, d, phi) and 15 waypoints
LIGHTS = TrafficConfig(lights=True)
LIMIT = 30 / 3.6

STATIC_DIGEST = "742e229ebd352debf1f9cc709c5cfb3fce1ea2cf927499edf020d98529c4fd3c"
"""sha256 of `_static_run` with the env and expert of commit 1106530, before traffic."""


def _static_run(config: EnvConfig) -> tuple[str, set[str]]:
    """The expert with seeded noise on its actions, 900 steps in each town: a digest of
    every observation and reward, and the info keys."""
    h = hashlib.sha256()
    keys: set[str] = set()
    for town, seed in (("town01", 7), ("town02", 3)):
        env = TownDriveEnv(town, config)
        obs, info = env.reset(seed=seed)
        ex = ExpertDriver(env.config)
        ex.reset()
        h.update(obs.tobytes())
        rng = np.random.default_rng(0)
        for _ in range(900):
            a = ex.act(obs) + rng.normal(0, 0.05, 2).astype(np.float32)
            obs, r, terminated, truncated, info = env.step(a)
            h.update(obs.tobytes())
            h.update(np.float64(r).tobytes())
            if terminated or truncated:
                break
        keys |= set(info)
        env.close()
    return h.hexdigest(), keys


def _through_junction(town, start_before_m: float) -> Route:
    """Road lane r3f2-r3f3 (105 m), straight over junction j6, 20 m into r11f0: a route
    that starts `start_before_m` before j6's stop line."""
    a, c, b = (town.lane_by_id[k] for k in ("r3f2-r3f3", "j6:r3f3-r11f0", "r11f0-r11f1"))
    return Route(town, [a, c, b], a.length - start_before_m, 20.0)


# ---- "none" is the static env -----------------------------------------------------------


def test_none_is_the_static_env_bit_for_bit():
    digest, keys = _static_run(EnvConfig())
    assert digest == STATIC_DIGEST
    assert _static_run(EnvConfig(traffic=TrafficConfig()))[0] == STATIC_DIGEST
    assert "actors" not in keys and "collision_with" not in keys
    env = TownDriveEnv("town01", EnvConfig(traffic="none"))
    assert env.observation_space.shape == (STATE,) and env.traffic is None
    assert env.reset(seed=0)[0].shape == (STATE,)


def test_config_round_trips_and_refuses_bad_traffic():
    cfg = EnvConfig(traffic=TrafficConfig.preset("busy"))
    assert from_dict(EnvConfig, to_dict(cfg)) == cfg
    assert from_dict(EnvConfig, to_dict(EnvConfig(traffic="light"))).traffic == "light"
    assert from_dict(EnvConfig, {}) == EnvConfig()  # configs saved before traffic
    with pytest.raises(ValueError, match="EnvConfig.traffic is 'rush', expected a preset"):
        EnvConfig(traffic="rush")
    with pytest.raises(ValueError, match="EnvConfig.traffic_backend is 'x'"):
        EnvConfig(traffic_backend="x")


def test_traffic_envs_are_registered(town01):
    env = gym.make("whydrive/Town02Traffic-v0")
    assert env.unwrapped.config.traffic == "busy"
    assert env.observation_space.shape == (STATE + N_HAZARD,)
    env.close()


# ---- hazard features ----------------------------------------------------------------------


def test_hazard_features_absent_and_parked_car_present(town01):
    # Parked cars alone need no SUMO. Find one standing on a lane the route can follow.
    env = TownDriveEnv(town01, EnvConfig(traffic=TrafficConfig(parked_cars=16)))
    assert len(HAZARD_FEATURES) == N_HAZARD == 23
    lanes = [ln for ln in town01.lanes if ln.element in town01.road_by_id and ln.length > 80]
    for ln in lanes:
        obs, info = env.reset(seed=0, options={"route": Route(town01, [ln], 0.0, ln.length - 1),
                                               "speed": 5.0})
        if info["parked_car"] is not None:
            break
    else:
        pytest.fail("no parked car on any long lane")
    assert obs.shape == (STATE + N_HAZARD,) and env.observation_space.contains(obs)
    hz = obs[STATE:]
    # No car, light, pedestrian or zebra: those groups say nothing; the limit is always
    # there.
    for group in (slice(0, 3), slice(3, 8), slice(8, 12), slice(16, 20), slice(20, 23)):
        assert np.array_equal(hz[group], HAZARD_ABSENT[group])
    assert HAZARD_ABSENT[[1, 4, 9, 13, 17, 21, 22]].tolist() == [1.0] * 7  # capped distances
    assert hz[15] == pytest.approx(LIMIT / 15.0)
    # The parked car: present, its gap and the 1.15 m its flank leaves from the lane centre.
    park = info["parked_car"]
    assert hz[12] == 1.0 and hz[13] == pytest.approx(park["gap_m"] / 50.0, abs=1e-6)
    assert park["clearance_m"] == pytest.approx(1.15, abs=0.03)
    assert hz[14] == pytest.approx(park["clearance_m"] / 2.0, abs=1e-6)
    k = park["id"]
    act = info["actors"]
    assert act["kind"][k] == "parked_car"
    # In the car's frame: ahead, to the right, by the gap plus the two half lengths.
    assert act["y"][k] < -1.15
    assert act["x"][k] - 2.5 - act["length"][k] / 2 == pytest.approx(park["gap_m"], abs=0.1)
    # The expert passes it in its lane.
    ex = ExpertDriver(env.config)
    ex.reset()
    while True:
        obs, r, terminated, truncated, info = env.step(ex.act(obs))
        assert info["in_lane"]
        if terminated or truncated:
            break
    assert info["outcome"] == "goal"


def test_light_features_and_the_gymnasium_checker(town01):
    env = TownDriveEnv(town01, EnvConfig(traffic=LIGHTS))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(env, skip_render_check=True)
    obs, info = env.reset(seed=0, options={"route": _through_junction(town01, 40.0)})
    hz = obs[STATE:]
    assert hz[3] == 1.0 and hz[4] == pytest.approx(info["stop_line_m"] / 100.0, abs=1e-6)
    assert info["stop_line_m"] == pytest.approx(40.0 - 2.5, abs=0.3)  # from the front bumper
    assert hz[5:8].sum() == 1.0 and "Gyr"[int(np.argmax(hz[5:8]))] == info["light_state"]
    assert np.array_equal(hz[:3], HAZARD_ABSENT[:3])  # no cars
    # The junction's zebra starts at the stop line (4 m wide, and half a metre each side).
    zebra = info["zebra"]
    assert hz[20] == 1.0 and zebra["distance_m"] == pytest.approx(hz[21] * 50.0, abs=1e-4)
    assert zebra["distance_m"] == pytest.approx(info["stop_line_m"] - 0.5, abs=0.3)
    assert zebra["far_m"] - zebra["distance_m"] == pytest.approx(5.0, abs=0.6)
    env.close()


# ---- collisions and violations --------------------------------------------------------------


def test_collision_with_a_pedestrian_ends_with_minus_200_and_is_classed(town01):
    # Far off the route, nothing else is checked: the car is put on a pedestrian.
    env = TownDriveEnv(town01, EnvConfig(traffic=TrafficConfig(pedestrians=6),
                                         departure_offset_m=1e6))
    env.reset(seed=2)
    act = env.traffic.actors()
    k = int(np.flatnonzero((act.kind == 2) & act.active)[0])
    env.car.position = np.array([act.x[k], act.y[k]])
    env.car.heading = float(act.yaw[k])
    env.car.speed = 0.0
    _, r, terminated, _, info = env.step(np.array([0.0, -1.0]))
    assert terminated and r == -200.0
    assert info["outcome"] == "collision" and info["collision_with"] == "pedestrian"
    env.close()


def test_crossing_the_stop_line_on_red_is_a_violation(town01):
    env = TownDriveEnv(town01, EnvConfig(traffic=LIGHTS))
    obs, info = env.reset(seed=0, options={"route": _through_junction(town01, 20.0),
                                           "speed": 0.0})
    # Wait for the light to turn red, then drive over the line at 1.5 m/s^2.
    prev = info["light_state"]
    for _ in range(3000):
        obs, r, *_, info = env.step(np.array([0.0, -1.0]))
        if prev == "y" and info["light_state"] == "r":
            break
        prev = info["light_state"]
    else:
        pytest.fail("the light never turned red")
    for _ in range(300):
        obs, r, terminated, truncated, info = env.step(np.array([0.0, 0.5]))
        if info["red_light_violation"]:
            break
    assert info["red_light_violation"] and info["red_light_violations"] == 1
    v, d, phi = info["speed_mps"], info["d_m"], info["phi_rad"]
    assert v < LIMIT
    paper = abs(v * math.cos(phi)) - abs(v * math.sin(phi)) - abs(v) * abs(d)
    assert r == pytest.approx(paper - env.config.red_light_penalty)
    # Once, and the episode goes on.
    for _ in range(60):
        obs, r, terminated, truncated, info = env.step(np.array([0.0, 0.3]))
    assert not terminated and info["red_light_violations"] == 1
    env.close()


def test_the_tyres_cap_lateral_acceleration(town01):
    env = TownDriveEnv(town01, EnvConfig(traffic=TrafficConfig(parked_cars=1)))
    env.reset(seed=0, options={"speed": 14.0})
    for _ in range(60):
        *_, terminated, _, info = env.step(np.array([1.0, 1.0]))
        assert info["lateral_accel_mps2"] <= env.config.tyre_lateral_accel_mps2 + 1e-9
        if terminated:
            break
    assert info["max_lateral_accel_mps2"] == pytest.approx(6.0, abs=0.05)
    # At 14 m/s full lock turns a radius of 33 m, not the 5.9 m it would without the cap.
    assert info["speed_mps"] > 13.0


# ---- the expert ---------------------------------------------------------------------------


def test_expert_stops_at_red_goes_on_green_and_keeps_the_limit(town01):
    env = TownDriveEnv(town01, EnvConfig(traffic=LIGHTS))
    route = _through_junction(town01, 100.0)
    ex = ExpertDriver(env.config)
    stopped_at_red = 0
    for seed in range(4):  # the light is red on arrival for some seeds, not all
        obs, info = env.reset(seed=seed, options={"route": route, "speed": 5.0})
        ex.reset()
        v_max, waited = 0.0, False
        while True:
            obs, r, terminated, truncated, info = env.step(ex.act(obs))
            v_max = max(v_max, info["speed_mps"])
            if info["light_state"] == "r" and info["speed_mps"] < 0.05:
                assert 0.0 <= info["stop_line_m"] < 2.0  # waits at the line, not past it
                waited = True
            if terminated or truncated:
                break
        assert info["outcome"] == "goal" and info["red_light_violations"] == 0
        assert info["speed_limit_excess_s"] == 0.0 and LIMIT - 1.0 < v_max <= LIMIT
        stopped_at_red += waited
    assert stopped_at_red >= 1
    env.close()


def test_expert_stops_behind_a_stopped_car_and_follows_it_off(town01):
    env = TownDriveEnv(town01, EnvConfig(traffic=TrafficConfig(cars=1)))
    lane = town01.lane_by_id["r11f0-r11f1"]
    obs, info = env.reset(seed=0, options={"route": Route(town01, [lane], 5.0, 115.0),
                                           "speed": 6.0})
    # SUMO's car, moved 55 m down the ego's lane and held there.
    tr = env.traffic
    api, vid = tr._api, tr._car_ids[0]
    x, y = lane.piece.point_at(60.0)
    h = lane.piece.heading_at(60.0)
    half = tr.actors().length[0] / 2
    api.vehicle.moveToXY(vid, "", 0, x + half * math.cos(h), y + half * math.sin(h),
                         90.0 - math.degrees(h), keepRoute=2)
    api.vehicle.setSpeed(vid, 0.0)
    ex = ExpertDriver(env.config)
    ex.reset()
    obs, *_ = env.step(ex.act(obs))
    # Placed freely, SUMO gives it a route of the one edge: a few more, so that it stays.
    edges = [api.vehicle.getRoadID(vid)]
    for _ in range(4):
        edges.append(tr.net.successors[edges[-1]][0])
    api.vehicle.setRoute(vid, edges)
    for _ in range(450):
        obs, r, terminated, truncated, info = env.step(ex.act(obs))
        assert not terminated
    assert info["speed_mps"] < 0.05 and 1.0 < info["lead_car"]["gap_m"] < 4.0
    assert obs[STATE] == 1.0  # the lead car's flag: the expert read it from the observation
    api.vehicle.setSpeed(vid, -1)  # SUMO drives it again
    for _ in range(300):
        obs, r, terminated, truncated, info = env.step(ex.act(obs))
        if terminated:
            break
    assert info["collision_with"] == "none" and info["speed_mps"] > 3.0
    env.close()


def test_evaluation_reports_the_rules():
    cfg = EnvConfig(traffic=TrafficConfig(lights=True, parked_cars=8, pedestrians=6))
    res = evaluate_driver("town02", expert_policy, routes=2, seed=0, env_config=cfg)
    assert res["success_rate"] == 1.0 and res["traffic"] == "custom"
    assert res["collisions_by_class"] == {"car": 0, "parked_car": 0, "pedestrian": 0,
                                          "prop": 0}
    assert res["red_light_violations"] == 0 and res["speed_limit_excess_s"] == 0.0
    assert 0 < res["max_lateral_accel_mps2"] < 6.0
    assert res["time_stopped_s"] >= 0 and res["mean_moving_speed_mps"] >= res["mean_speed_mps"]


def test_two_envs_in_one_process_and_seeded_resets_repeat(town02):
    # libsumo runs one simulation per process: the second env falls back to a SUMO
    # subprocess, and the same seed gives the same traffic either way.
    cfg = EnvConfig(traffic=TrafficConfig(cars=4, pedestrians=4, lights=True))
    a, b = TownDriveEnv(town02, cfg), TownDriveEnv(town02, cfg)
    try:
        oa, _ = a.reset(seed=4)
        ob, _ = b.reset(seed=4)
        assert a.traffic._backend == "libsumo" and b.traffic._backend == "traci"
        for _ in range(30):
            oa, *_, ia = a.step(np.array([0.0, 0.2]))
            ob, *_, ib = b.step(np.array([0.0, 0.2]))
        assert np.array_equal(oa, ob)
        assert np.allclose(ia["actors"]["x"], ib["actors"]["x"])
    finally:
        a.close()
        b.close()


def test_expert_yields_to_a_pedestrian_stepping_out(town01):
    env = TownDriveEnv(town01, EnvConfig(traffic=TrafficConfig(jaywalkers=1)))
    lane = town01.lane_by_id["r3f2-r3f3"]  # along r3's 105 m straight, piece 2
    obs, info = env.reset(seed=0, options={"route": Route(town01, [lane], 10.0, 100.0),
                                           "speed": 8.0})
    # The jaywalker steps off the curb 25 m ahead of the ego and crosses both lanes.
    tr = env.traffic
    jay = tr._jay
    w = jay.walkers[0]
    w.road, w.index, w.piece = lane.element, 2, town01.road_by_id[lane.element].pieces[2]
    w.s, w.side, w.lat, w.next_cross = 35.0, -1.0, -jay.sidewalk_lat, 10**9
    jay.start_crossing(0)
    tr._add_obstacles(0)
    ex = ExpertDriver(env.config)
    ex.reset()
    seen, slowest = False, math.inf
    while True:
        obs, r, terminated, truncated, info = env.step(ex.act(obs))
        if info["walker"] is not None:  # walking across: features 16-19
            assert obs[STATE + 16] == 1.0 and info["walker"]["id"] == len(tr.actors()) - 1
            seen = True
            slowest = min(slowest, info["speed_mps"])
            assert info["walker"]["distance_m"] > 1.0
        if terminated or truncated:
            break
    assert seen and slowest < 1.0
    assert info["outcome"] == "goal" and info["collision_with"] == "none"
    env.close()
