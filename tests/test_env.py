import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import whydrive.env  # noqa: F401
from whydrive.agent.expert import ExpertDriver
from whydrive.config import EnvConfig
from whydrive.env.town_env import TownDriveEnv
from whydrive.world.route import Route


@pytest.mark.parametrize("env_id", ["whydrive/Town01-v0", "whydrive/Town02-v0"])
def test_registered_envs_pass_the_checker(env_id):
    env = gym.make(env_id)
    check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=3)
    assert obs.shape == (33,)
    assert 200 <= info["route_length_m"] <= 2000


def test_env_for_a_town_file_and_a_generated_town(tmp_path, town02):
    path = town02.save(tmp_path / "t.json")
    env = gym.make("whydrive/Town-v0", town=str(path))
    env.reset(seed=0)
    env = gym.make("whydrive/Town-v0", town="generated:5:4x4")
    env.reset(seed=0)


def test_reward_is_exactly_the_papers(town01):
    env = TownDriveEnv(town01)
    env.reset(seed=1)
    rng = np.random.default_rng(0)
    for _ in range(60):
        _, r, terminated, _, info = env.step(rng.uniform([-0.1, 0.0], [0.1, 0.5]))
        if terminated:
            break
        v, d, phi = info["speed_mps"], info["d_m"], info["phi_rad"]
        expected = abs(v * math.cos(phi)) - abs(v * math.sin(phi)) - abs(v) * abs(d)
        assert math.isclose(r, expected, rel_tol=1e-12, abs_tol=1e-12)


def test_observation_is_the_papers_state(town01):
    env = TownDriveEnv(town01)
    obs, info = env.reset(seed=2)
    obs, *_ , info = env.step(np.array([0.2, 0.3]))
    assert obs[0] == pytest.approx(info["speed_mps"], abs=1e-5)
    assert obs[1] == pytest.approx(info["d_m"], abs=1e-5)
    assert obs[2] == pytest.approx(info["phi_rad"], abs=1e-5)
    wp = obs[3:].reshape(15, 2)
    assert np.all(np.diff(wp[:, 0]) > 0)  # ahead of the car, in order
    assert np.allclose(np.hypot(*np.diff(wp, axis=0).T), 2.5, atol=0.1)


def test_departure_ends_with_minus_200(town01):
    env = TownDriveEnv(town01)
    env.reset(seed=0)
    for _ in range(500):
        _, r, terminated, truncated, info = env.step(np.array([1.0, 1.0]))
        if terminated:
            break
    assert info["outcome"] == "departure" and r == -200.0


def test_goal_ends_with_plus_100(town01):
    env = TownDriveEnv(town01)
    lane = next(ln for ln in town01.lanes if ln.element in town01.road_by_id
                and ln.length > 40)
    route = Route(town01, [lane], 0.0, 30.0)
    obs, _ = env.reset(seed=0, options={"route": route, "speed": 5.0})
    driver = ExpertDriver(env.config)
    for _ in range(400):
        obs, r, terminated, truncated, info = env.step(driver.act(obs))
        if terminated:
            break
    assert info["outcome"] == "goal" and info["is_success"] and r == 100.0


def test_time_limit_truncates(town01):
    env = TownDriveEnv(town01, EnvConfig(time_limit_mean_speed_mps=1e6))
    env.reset(seed=0, options={"speed": 0.0})
    for k in range(2000):
        _, _, terminated, truncated, info = env.step(np.array([0.0, -1.0]))
        if terminated or truncated:
            break
    assert truncated and not terminated and info["outcome"] == "timeout"
    assert k + 1 == pytest.approx(20.0 * 30, abs=2)


def test_collision_with_a_prop(town01):
    env = TownDriveEnv(town01, EnvConfig(departure_offset_m=10.0))
    env.reset(seed=0)
    sides = env._sides
    i = next(i for i, ks in sorted(sides.candidates.items())
             if any(town01.props[k].kind == "pole" for k in ks))
    pole = next(town01.props[k] for k in sides.candidates[i] if town01.props[k].kind == "pole")
    assert not env.props.collides(env.route.x[i], env.route.y[i], env.route.heading[i], i, 0.0,
                                  sides)
    # Park the car on the pole: the next step is a collision.
    env.i = i
    env.car.position = np.array([pole.x, pole.y])
    env.car.speed = 0.0
    _, r, terminated, _, info = env.step(np.array([0.0, 0.0]))
    assert terminated and info["outcome"] == "collision" and r == -200.0


def test_info_carries_the_ground_truth(town01):
    env = TownDriveEnv(town01)
    _, info = env.reset(seed=5)
    for key in ("maneuver", "lane", "element", "curvature_ahead", "junction_distance_m",
                "junction_branch", "prop_left_m", "prop_right_m", "speed_mps", "steering",
                "in_lane"):
        assert key in info
    assert info["junction_branch"] in ("left", "right", "straight", "none")


def test_seeded_resets_repeat(town01):
    a, b = TownDriveEnv(town01), TownDriveEnv(town01)
    oa, ia = a.reset(seed=11)
    ob, ib = b.reset(seed=11)
    assert np.array_equal(oa, ob) and ia == ib


def test_action_repeat_sums_ticks(town01):
    env = TownDriveEnv(town01, EnvConfig(action_repeat=3))
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([0.0, 0.0]))
    assert info["t_s"] == pytest.approx(3 / 30)


@pytest.mark.parametrize("name", ["town01", "town02"])
def test_expert_drives_routes(name):
    from whydrive.agent.evaluate import evaluate_driver

    def make(cfg):
        d = ExpertDriver(cfg)
        return d.act, d.reset

    result = evaluate_driver(name, make, routes=12, seed=100)
    assert result["success_rate"] == 1.0
    assert result["mean_speed_mps"] >= 6.0


def test_rgb_array_render_and_camera_observation(town02):
    env = TownDriveEnv(town02, EnvConfig(observe_camera=True, camera_width=96,
                                         camera_height=72, camera_every=3),
                       render_mode="rgb_array")
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    assert obs["camera"].shape == (72, 96, 3) and obs["camera"].dtype == np.uint8
    frames = [obs["camera"]]
    for _ in range(6):
        obs, *_ = env.step(np.array([0.0, 0.5]))
        frames.append(obs["camera"])
    # A new frame every third step; the same one in between.
    assert np.array_equal(frames[1], frames[2]) and not np.array_equal(frames[2], frames[3])
    assert env.render().shape == (72, 96, 3)
    env.close()
    check_env(TownDriveEnv(town02, EnvConfig(observe_camera=True, camera_width=64,
                                             camera_height=48)), skip_render_check=True)
