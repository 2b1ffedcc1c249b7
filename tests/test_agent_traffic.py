"""The DDPG agent in traffic: its observation, warm start from the static agent, training."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch as th

from whydrive.agent.policy import AgentDriver
from whydrive.agent.train import AgentConfig, make_training_env, train_agent, warm_start
from whydrive.agent.wrappers import ObservationScaling
from whydrive.env.hazards import N_HAZARD
from whydrive.paths import AGENT_DIR


def test_scaling_covers_the_hazard_features():
    cfg = AgentConfig(traffic="busy").env_config()
    assert cfg.red_light_ends_episode and cfg.has_traffic
    sc = ObservationScaling.for_env(cfg)
    assert sc.n_hazard == N_HAZARD and sc.size == 3 + 2 * cfg.n_waypoints + N_HAZARD
    assert (sc.divisors()[-N_HAZARD:] == 1.0).all()
    assert ObservationScaling.for_env(AgentConfig().env_config()).n_hazard == 0
    with pytest.raises(ValueError, match="traffic is 'rush', expected none, light or busy"):
        AgentConfig(traffic="rush")


def test_warm_start_drives_as_the_static_agent_until_it_learns(tmp_path):
    from whydrive.agent.train import _new_model

    config = AgentConfig(traffic="busy")
    env = make_training_env(config)
    try:
        model = _new_model(config, env)
        warm_start(model, AGENT_DIR)
        static = AgentDriver(AGENT_DIR)
        rng = np.random.default_rng(0)
        n = static.scaling.size
        for _ in range(5):
            obs = env.observation_space.sample()
            obs[n:] = rng.uniform(-1, 1, N_HAZARD)  # whatever the hazards say
            with th.no_grad():
                a = model.actor(th.as_tensor(obs[None])).numpy()[0]
            # The static agent sees the same (scaled) paper state.
            raw = obs[:n] * static.scaling.divisors()
            assert np.allclose(a, static.action(raw), atol=1e-5)
        w = model.critic.qf0[0].weight
        assert th.all(w[:, n:n + N_HAZARD] == 0)
    finally:
        env.close()


def test_training_in_traffic_runs_and_resumes(tmp_path):
    out = tmp_path / "run"
    cfg = AgentConfig(traffic="busy", episodes=2, init_from=str(AGENT_DIR), learning_starts=0,
                      route_max_m=300.0)
    train_agent(cfg, out, progress=False)
    driver = AgentDriver(out)
    assert driver.scaling.n_hazard == N_HAZARD
    obs = np.zeros(driver.scaling.size, np.float32)
    assert driver.action(obs).shape == (2,)
    import dataclasses

    train_agent(dataclasses.replace(cfg, episodes=3), out, resume=True, progress=False)
    from whydrive.agent.train import read_episodes

    rows = read_episodes(out)
    assert len(rows) == 3
    assert {r["outcome"] for r in rows} <= {"goal", "departure", "collision", "timeout",
                                            "red_light"}


def test_sigterm_checkpoints_like_ctrl_c(tmp_path):
    import json
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "run"
    code = ("from whydrive.agent.train import AgentConfig, train_agent, TrainingInterrupted\n"
            "try:\n"
            f"    train_agent(AgentConfig(episodes=10000, route_max_m=300.0), {str(out)!r},"
            " progress=False)\n"
            "except TrainingInterrupted:\n"
            "    raise SystemExit(130)\n")
    proc = subprocess.Popen([sys.executable, "-c", code])
    try:
        csv = out / "episodes.csv"
        deadline = time.time() + 120
        while time.time() < deadline:
            if csv.is_file() and len(csv.read_text().splitlines()) >= 4:  # 2 episodes
                break
            time.sleep(0.2)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=60) == 130
    finally:
        proc.kill()
    meta = json.loads((out / "agent.json").read_text())
    assert meta["status"] == "interrupted" and meta["episodes_done"] >= 2
    assert (out / "train_state.pkl").is_file()


def test_demonstrations_fit_the_actor_and_survive_resume(tmp_path):
    import dataclasses

    from whydrive.agent.train import read_episodes

    out = tmp_path / "demo-run"
    cfg = AgentConfig(traffic="busy", episodes=1, demo_steps=400, bc_steps=400,
                      critic_warmup_steps=20, bc_alpha=2.5, route_max_m=300.0)
    train_agent(cfg, out, progress=False)
    demos = np.load(out / "demonstrations.npz")
    assert demos["observations"].shape == (400, ObservationScaling.for_env(
        cfg.env_config()).size) and demos["actions"].shape == (400, 2)
    # The actor drives close to the expert on the expert's own observations.
    driver = AgentDriver(out)
    raw = demos["observations"] * driver.scaling.divisors()
    pred = np.array([driver.action(o) for o in raw[:100]])
    assert np.mean((pred - demos["actions"][:100]) ** 2) < 0.05
    train_agent(dataclasses.replace(cfg, episodes=2), out, resume=True, progress=False)
    assert len(read_episodes(out)) == 2
    with pytest.raises(ValueError, match="need demonstrations"):
        AgentConfig(bc_steps=10)


def test_dagger_labels_the_agents_own_states_with_the_experts_actions(tmp_path):
    import dataclasses

    from whydrive.agent.expert import ExpertDriver
    from whydrive.agent.train import read_episodes

    out = tmp_path / "dagger-run"
    cfg = AgentConfig(traffic="busy", episodes=1, demo_steps=300, bc_steps=100,
                      critic_warmup_steps=10, bc_alpha=2.5, dagger=True, route_max_m=300.0)
    train_agent(cfg, out, progress=False)
    steps = read_episodes(out)[0]["length"]
    demos = np.load(out / "demonstrations.npz")
    # The expert's 300 steps, then one pair per step the agent drove.
    assert len(demos["observations"]) == 300 + steps
    # Each added pair is the expert's action on that observation (its first step from a
    # fresh expert: no state carried over yet).
    env_cfg = cfg.env_config()
    divisors = ObservationScaling.for_env(env_cfg).divisors()
    expert = ExpertDriver(env_cfg)
    first = demos["observations"][300]
    assert np.allclose(expert.act(first * divisors), demos["actions"][300], atol=1e-6)
    # The agent's own states differ from the expert's demonstration states.
    assert not np.allclose(demos["observations"][300:300 + steps][-1],
                           demos["observations"][:300][-1])
    train_agent(dataclasses.replace(cfg, episodes=2), out, resume=True, progress=False)
    steps2 = read_episodes(out)[1]["length"]
    assert len(np.load(out / "demonstrations.npz")["observations"]) == 300 + steps + steps2
    with pytest.raises(ValueError, match="needs bc_alpha"):
        AgentConfig(demo_steps=10, dagger=True)
    # The polish after the last episode: the actor refit to every labelled state, so its
    # weighted error on them drops; the target actor is the actor.
    import torch as th

    from whydrive.agent.ddpg import TwoRateDDPG
    from whydrive.agent.polish import weighted_bc_loss

    def fit_error() -> float:
        m = TwoRateDDPG.load(out / "model.zip", device="cpu", buffer_size=1)
        d = np.load(out / "demonstrations.npz")
        with th.no_grad():
            return float(weighted_bc_loss(m.actor(th.as_tensor(d["observations"])),
                                          th.as_tensor(d["actions"])))

    before = fit_error()
    train_agent(dataclasses.replace(cfg, episodes=2, polish_steps=300), out, resume=True,
                progress=False)
    assert len(read_episodes(out)) == 2  # no episode driven, only the polish
    assert fit_error() < 0.7 * before
    m = TwoRateDDPG.load(out / "model.zip", device="cpu", buffer_size=1)
    assert m.demos is None  # the demonstrations live in their own file, not in the model
    for a, b in zip(m.actor.parameters(), m.actor_target.parameters(), strict=True):
        assert th.equal(a, b)
    # A fresh polish forgets the actor it starts from: polished again, the same actor.
    fresh = dataclasses.replace(cfg, episodes=2, polish_steps=200, polish_fresh=True,
                                polish_weight=30.0, polish_lr=1e-3, polish_ema=0.99)
    actors = []
    for _ in range(2):
        train_agent(fresh, out, resume=True, progress=False)
        m = TwoRateDDPG.load(out / "model.zip", device="cpu", buffer_size=1)
        actors.append([p.detach().clone() for p in m.actor.parameters()])
    assert all(th.equal(a, b) for a, b in zip(*actors, strict=True))
    assert fit_error() < 0.7 * before
    # DAgger rounds on the polished actor: they drive and refit, their labels stay out of the
    # run's demonstrations (so the polish repeats exactly), and agent.json reports them.
    n_demos = len(np.load(out / "demonstrations.npz")["observations"])
    rounds = dataclasses.replace(fresh, polish_rounds=2, polish_round_episodes=1,
                                 polish_round_steps=50)
    train_agent(rounds, out, resume=True, progress=False)
    report = json.loads((out / "agent.json").read_text())["polish_rounds"]
    assert [r["round"] for r in report] == [0, 1] and all(r["states"] > 0 for r in report)
    assert len(np.load(out / "demonstrations.npz")["observations"]) == n_demos
    m = TwoRateDDPG.load(out / "model.zip", device="cpu", buffer_size=1)
    assert not all(th.equal(a, b) for a, b in zip(actors[0], m.actor.parameters(),
                                                     strict=True))
    with pytest.raises(ValueError, match="polish_rounds"):
        AgentConfig(demo_steps=10, bc_alpha=0.5, polish_steps=5, polish_rounds=1)
    err = th.tensor([[0.0, 0.5]])
    assert weighted_bc_loss(err, th.zeros(1, 2)).item() == pytest.approx(0.25 * 6 / 2)
    assert weighted_bc_loss(err, th.zeros(1, 2), 30.0).item() == pytest.approx(0.25 * 16 / 2)
    for bad in ({"polish_weight": -1.0}, {"polish_ema": 1.0}, {"polish_lr": 0.0}):
        with pytest.raises(ValueError, match="polish_weight"):
            AgentConfig(**bad)
    with pytest.raises(ValueError, match="polish_steps"):
        AgentConfig(polish_steps=5)


def test_fit_actor_ends_on_the_moving_average_of_its_weights():
    import types

    import torch as th

    from whydrive.agent.ddpg import Demonstrations
    from whydrive.agent.polish import fit_actor

    rng = np.random.default_rng(0)
    demos = Demonstrations(rng.normal(size=(64, 3)).astype(np.float32),
                           rng.uniform(-1, 1, size=(64, 2)).astype(np.float32))

    def run(ema: float) -> tuple[th.Tensor, th.Tensor]:
        th.manual_seed(0)
        m = types.SimpleNamespace(actor=th.nn.Linear(3, 2), actor_target=th.nn.Linear(3, 2))
        start = m.actor.weight.detach().clone()
        fit_actor(m, demos, 1, np.random.default_rng(1), lr=0.1, ema=ema)
        assert th.equal(m.actor_target.weight, m.actor.weight)
        return start, m.actor.weight.detach().clone()

    start, last = run(0.0)
    assert not th.allclose(start, last)
    _, averaged = run(0.25)  # one step: 0.25 of the start, 0.75 of the step's weights
    assert th.allclose(averaged, 0.25 * start + 0.75 * last, atol=1e-6)
