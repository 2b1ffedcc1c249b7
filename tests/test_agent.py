"""The DDPG driver: two learning rates, training artefacts, resume, the committed checkpoint."""

from __future__ import annotations

import json
import pickle
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch as th
from PIL import Image

from whydrive.agent.ddpg import TwoRateDDPG
from whydrive.agent.evaluate import evaluate_driver, run_episode
from whydrive.agent.expert import ExpertDriver
from whydrive.agent.policy import AgentDriver, load_agent_policy
from whydrive.agent.train import (
    AgentConfig,
    TrainingInterrupted,
    export_agent,
    make_training_env,
    read_agent_json,
    read_episodes,
    train_agent,
)
from whydrive.agent.wrappers import ObservationScaling, RewardScale
from whydrive.config import EnvConfig, from_dict, to_dict
from whydrive.env.town_env import TownDriveEnv

COMMITTED = Path(__file__).resolve().parents[1] / "models" / "agent-town01"

# A tiny run: short routes, a small buffer, gradient steps from step 50 on.
TINY = AgentConfig(episodes=4, seed=3, learning_starts=50, buffer_size=5_000,
                   route_min_m=60.0, route_max_m=120.0, checkpoint_every=2)


def _weights(run_dir: Path) -> list[np.ndarray]:
    model = TwoRateDDPG.load(run_dir / "model.zip", device="cpu", buffer_size=1)
    return [p.detach().numpy().copy() for p in model.policy.parameters()]


# ---- DDPG with two learning rates -------------------------------------------------------


def test_both_learning_rates_are_in_force_after_learn() -> None:
    env = make_training_env(TINY)
    model = TwoRateDDPG("MlpPolicy", env, actor_learning_rate=1e-4, critic_learning_rate=1e-3,
                        learning_starts=30, batch_size=8, buffer_size=1_000,
                        policy_kwargs={"net_arch": [16]}, seed=0, device="cpu")
    actor_before = [p.detach().clone() for p in model.actor.parameters()]
    model.learn(total_timesteps=80)
    assert model._n_updates >= 40  # `learn` did gradient steps, each re-applying the rates
    assert [g["lr"] for g in model.actor.optimizer.param_groups] == [1e-4]
    assert [g["lr"] for g in model.critic.optimizer.param_groups] == [1e-3]
    assert model.learning_rates() == {"actor": 1e-4, "critic": 1e-3}
    # The optimizers hold the networks they are named after, and the actor did move.
    actor_params = {id(p) for p in model.actor.parameters()}
    assert {id(p) for g in model.actor.optimizer.param_groups for p in g["params"]} \
        == actor_params
    assert any(not th.equal(a, b) for a, b in zip(actor_before, model.actor.parameters(),
                                                   strict=True))


def test_learning_rate_schedules_follow_progress() -> None:
    env = make_training_env(TINY)
    model = TwoRateDDPG("MlpPolicy", env, actor_learning_rate=lambda p: 1e-4 * (0.5 + 0.5 * p),
                        critic_learning_rate=lambda p: 1e-3 * (0.5 + 0.5 * p), learning_starts=20,
                        batch_size=8, buffer_size=1_000, policy_kwargs={"net_arch": [16]},
                        seed=0, device="cpu")
    model.learn(total_timesteps=60)
    # The last gradient step ran at progress remaining 0: each rate at half its start.
    assert model.learning_rates() == pytest.approx({"actor": 5e-5, "critic": 5e-4})


def test_one_shared_learning_rate_is_refused() -> None:
    with pytest.raises(TypeError, match="actor_learning_rate"):
        TwoRateDDPG("MlpPolicy", make_training_env(TINY), learning_rate=1e-3)


# ---- wrappers -----------------------------------------------------------------------------


def test_reward_scale_keeps_terminal_rewards() -> None:
    env = RewardScale(TownDriveEnv("town01", EnvConfig(action_repeat=3)), scale=0.1)
    env.reset(seed=5)
    while True:  # steer hard left until the car leaves its lane
        _, r, terminated, truncated, info = env.step(np.array([1.0, 0.5], dtype=np.float32))
        if terminated or truncated:
            break
        assert r == pytest.approx(0.1 * info["paper_reward"])
    assert info["outcome"] == "departure"
    assert r == pytest.approx((info["paper_reward"] + 200.0) * 0.1 - 200.0)


def test_observation_scaling_maps_expert_drives_to_about_one() -> None:
    cfg = EnvConfig(action_repeat=3)
    env, expert = TownDriveEnv("town02", cfg), ExpertDriver(cfg)
    scale = ObservationScaling.for_env(cfg)
    obs, _ = env.reset(seed=1)
    seen = []
    for _ in range(400):
        seen.append(scale(obs))
        obs, _, terminated, truncated, _ = env.step(expert.act(obs))
        if terminated or truncated:
            obs, _ = env.reset()
    seen = np.array(seen)
    assert np.abs(seen[:, :3]).max() <= 1.0
    assert np.abs(seen).max() < 2.5
    assert np.abs(seen[:, 3:]).mean() > 0.1  # waypoints are not squashed to nothing


# ---- training runs ------------------------------------------------------------------------


def test_tiny_training_writes_checkpoint_csv_and_curve(tmp_path: Path) -> None:
    out = train_agent(TINY, tmp_path / "run", progress=False)
    meta = read_agent_json(out)
    assert meta["status"] == "complete" and meta["episodes_done"] == 4
    assert meta["seed"] == 3 and from_dict(AgentConfig, meta["config"]) == TINY
    assert meta["env_config"]["action_repeat"] == 3
    rows = read_episodes(out)
    assert [r["episode"] for r in rows] == [1, 2, 3, 4]
    assert all(r["outcome"] in {"goal", "departure", "collision", "timeout"} for r in rows)
    assert rows[-1]["env_steps"] == sum(r["length"] for r in rows) == meta["env_steps"]
    assert "seed=3" in (out / "episodes.csv").read_text().splitlines()[0]
    png = Image.open(out / "learning_curve.png")
    assert png.size[0] >= 600 and json.loads(png.info["Description"])["seed"] == 3
    assert (out / "replay_buffer.pkl").stat().st_size > 0
    # Routes differ from episode to episode.
    assert len({r["route_length_m"] for r in rows}) == len(rows)


def test_resume_continues_exactly_where_training_stopped(tmp_path: Path) -> None:
    whole = train_agent(TINY, tmp_path / "whole", progress=False)
    part = train_agent(replace(TINY, episodes=2), tmp_path / "part", progress=False)
    train_agent(TINY, part, resume=True, progress=False)
    a, b = read_episodes(whole), read_episodes(part)
    assert [r["episode"] for r in b] == [1, 2, 3, 4]
    strip = [{k: v for k, v in r.items() if k != "wall_s"} for r in a]
    assert strip == [{k: v for k, v in r.items() if k != "wall_s"} for r in b]
    for x, y in zip(_weights(whole), _weights(part), strict=True):
        np.testing.assert_array_equal(x, y)


def test_ctrl_c_writes_a_checkpoint_that_resume_finishes(tmp_path: Path,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    step = TownDriveEnv.step
    calls = {"n": 0}

    def interrupted_step(self, action):
        calls["n"] += 1
        if calls["n"] == 130:  # inside the second or a later episode
            raise KeyboardInterrupt
        return step(self, action)

    monkeypatch.setattr(TownDriveEnv, "step", interrupted_step)
    run = tmp_path / "run"
    with pytest.raises(TrainingInterrupted) as err:
        train_agent(TINY, run, progress=False)
    done = err.value.episodes_done
    assert 1 <= done < TINY.episodes
    meta = read_agent_json(run)
    assert meta["status"] == "interrupted" and meta["episodes_done"] == done
    with (run / "train_state.pkl").open("rb") as fh:
        state = pickle.load(fh)
    assert state["episodes_done"] == done and state["format_version"] == 1
    assert [r["episode"] for r in read_episodes(run)] == list(range(1, done + 1))
    # The interrupted episode's steps stay in the replay buffer and the step counter.
    assert meta["env_steps"] > read_episodes(run)[-1]["env_steps"]

    monkeypatch.setattr(TownDriveEnv, "step", step)
    train_agent(TINY, run, resume=True, progress=False)
    assert [r["episode"] for r in read_episodes(run)] == [1, 2, 3, 4]
    assert read_agent_json(run)["status"] == "complete"


def test_runs_are_not_overwritten_or_resumed_with_another_config(tmp_path: Path) -> None:
    run = train_agent(replace(TINY, episodes=2), tmp_path / "run", progress=False)
    with pytest.raises(FileExistsError, match="already holds"):
        train_agent(TINY, run, progress=False)
    with pytest.raises(ValueError, match="2 episodes already"):
        train_agent(replace(TINY, episodes=1), run, resume=True, progress=False)
    with pytest.raises(ValueError, match="noise_sigma"):
        train_agent(replace(TINY, noise_sigma=0.5), run, resume=True, progress=False)
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        train_agent(TINY, tmp_path / "empty", resume=True, progress=False)


def test_agent_config_documents_the_paper_numbers_and_round_trips() -> None:
    cfg = AgentConfig()
    assert (cfg.actor_lr, cfg.critic_lr, cfg.tau, cfg.buffer_size, cfg.batch_size,
            cfg.gamma, cfg.episodes) == (1e-4, 1e-3, 0.001, 100_000, 32, 0.99, 500)
    assert from_dict(AgentConfig, json.loads(json.dumps(to_dict(cfg)))) == cfg
    with pytest.raises(ValueError, match="route_max_m"):
        AgentConfig(route_min_m=500.0, route_max_m=400.0)
    with pytest.raises(ValueError, match="batch_size"):
        AgentConfig(batch_size=0)


# ---- the committed checkpoint -------------------------------------------------------------


def test_committed_checkpoint_is_small_and_describes_itself() -> None:
    meta = read_agent_json(COMMITTED)
    assert meta["status"] == "complete" and meta["episodes_done"] == 500
    assert from_dict(AgentConfig, meta["config"]).town == "town01"
    assert not (COMMITTED / "replay_buffer.pkl").exists()
    assert sum(f.stat().st_size for f in COMMITTED.iterdir()) < 2_000_000


def test_committed_checkpoint_drives_new_routes_in_both_towns() -> None:
    make_policy = load_agent_policy(COMMITTED)
    for town, seed in (("town01", 777), ("town02", 888)):
        res = evaluate_driver(town, make_policy, routes=4, seed=seed,
                              env_config=EnvConfig(action_repeat=3))
        assert res["success_rate"] == 1.0, (town, res)
        assert res["mean_speed_mps"] >= 5.0, (town, res)


def test_agent_drives_the_same_at_30_hz_by_holding_its_actions() -> None:
    make_policy = load_agent_policy(COMMITTED)
    results = {}
    for repeat in (3, 1):
        env = TownDriveEnv("town01", EnvConfig(action_repeat=repeat))
        policy, reset = make_policy(env.config)
        results[repeat] = run_episode(env, policy, seed=4242, reset=reset)
    assert results[1].outcome == results[3].outcome == "goal"
    assert results[1].distance_m == pytest.approx(results[3].distance_m)
    assert results[1].time_s == pytest.approx(results[3].time_s)


def test_agent_refuses_an_env_it_was_not_trained_for(tmp_path: Path) -> None:
    driver = AgentDriver(COMMITTED)
    with pytest.raises(ValueError, match="action_repeat=2"):
        driver.for_env(EnvConfig(action_repeat=2))
    with pytest.raises(ValueError, match="n_waypoints"):
        driver.for_env(EnvConfig(action_repeat=3, n_waypoints=10))
    copy = export_agent(COMMITTED, tmp_path / "copy")
    obs = TownDriveEnv("town01", EnvConfig(action_repeat=3)).reset(seed=1)[0]
    np.testing.assert_array_equal(AgentDriver(copy).action(obs), driver.action(obs))
    meta = json.loads((copy / "agent.json").read_text())
    meta["format_version"] = 99
    (copy / "agent.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="format_version"):
        AgentDriver(copy)

