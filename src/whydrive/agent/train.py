"""Train the DDPG driver on random A* routes of a town (PAPER.md section 1).

The loop reads top to bottom in `train_agent` (CleanRL's shape): reset the env on a random
route, act with the actor plus Gaussian exploration noise, store the transition in SB3's
replay buffer, and after `learning_starts` steps do one SB3 DDPG gradient step per env step
(`TwoRateDDPG.train`: the paper's actor/critic rates, soft target updates with tau).

What is the paper's and what is not (all fields of `AgentConfig` say which):
- the paper's Table II: actor lr 1e-4, critic lr 1e-3, tau 0.001, replay buffer 100000,
  batch 32, discount 0.99; 500 episodes in the train town; the paper's state, action and
  reward (the env's).
- not the paper's: the agent acts at 10 Hz (each action held for 3 physics ticks); Gaussian
  exploration noise sigma 0.2 (the paper writes a_t = mu(s_t) + N_t without naming N); 1000
  uniform-random warm-up steps; a [64, 64] MLP for actor and critic; the observation scaled
  to about +-1 and the per-tick shaping reward scaled by 1/action_repeat (wrappers.py); one
  torch thread and denormal floats flushed to zero.

Measured (town01, 500 episodes, this 2-core CPU shared with other work; evaluation: 50
random routes per town from seed 10000, default route range; benchmarks/agent_train.py):
- the defaults, seed 0 (models/agent-town01): 100% goals in training from episode ~26 on,
  183882 agent steps, 12.3 min (load average ~3.5) and 15.4 min (load average 5-7) for the
  same, bit-identical run; 100% success in town01 and in town02 (never trained on), 14.4 and
  14.3 m/s mean speed. Seed 1: learns by episode ~26, 11.1 min, 100% / 100%, 14.4 / 14.3 m/s.
- reward scale: with the prototype's 1/30 (a reward per second) a departure's -200 outweighs
  200 m of driving and the agent learned to park: 0 goals in the first 59 episodes, each
  parked until the env's time limit (up to 4165 agent steps), and 0 goals in 500 episodes
  with the stall truncation below (mean speed under 0.5 m/s). 1/action_repeat learns in ~25
  episodes. At 30 Hz (action_repeat 1, so the paper's reward
  unscaled) the agent also learns in ~25 episodes, but an episode takes 3x the agent steps
  and gradient steps: 153 episodes in 10 min (100% / 100% on the evaluation routes already),
  so 500 would take ~30 min; hence 10 Hz.
- truncating training episodes after 10 s at a standstill (tried to save time) delayed
  learning to episode ~150 (seed 0) and ~250 (seed 1): the agent never had to learn to drive
  off from a stop. Not used.
- net size: one agent step (env, actor, gradient step) costs 3.4 ms with [64, 64] and
  6.6-7.5 ms with SB3's default [400, 300] (measured side by side): ~10 against ~20 min for
  500 episodes (the larger net's driving was not trained to the end).
- denormals: without flushing, the Adam state held 3612 denormal floats after 500 episodes
  and a gradient step cost 2.4-2.7 ms instead of 1.9-2.6 ms; the episodes were identical.
  Kept as a guard (the prototype saw a 40x slow-down with other networks).

Timeouts are truncations: the replay buffer stores them as such, so the critic bootstraps
through them instead of learning that the road ends there.

A run directory holds (each file written to a temporary name, then renamed):
  agent.json          format version, AgentConfig, seed, env config, observation scaling,
                      progress (episodes, env steps, status), library versions
  model.zip           the SB3 model (actor, critic, targets, optimizers; no replay buffer)
  replay_buffer.pkl   the replay buffer, for `resume`
  train_state.pkl     episode counter and every RNG state, for `resume`
  episodes.csv        one row per episode (a `#` header line names format version and seed)
  learning_curve.png  episode reward against episode with a moving average
Ctrl-C or SIGTERM writes a checkpoint (then raises `TrainingInterrupted`); so does every
`checkpoint_every` episodes; `resume=True` continues from the last one.
"""

from __future__ import annotations

import copy
import csv
import json
import os
import pickle
import shutil
import time
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import stable_baselines3
import torch as th
from gymnasium.utils import seeding
from stable_baselines3.common.logger import configure

from whydrive.agent.ddpg import Demonstrations, TwoRateDDPG
from whydrive.agent.polish import dagger_on_polished, fit_actor, reset_actor, weighted_bc_loss
from whydrive.agent.wrappers import ObservationScale, ObservationScaling, RewardScale
from whydrive.config import EnvConfig, from_dict, to_dict
from whydrive.env.town_env import TownDriveEnv

FORMAT_VERSION = 1
"""Version of the run-directory format (agent.json, train_state.pkl, episodes.csv)."""

AGENT_JSON = "agent.json"
MODEL_ZIP = "model.zip"
REPLAY_BUFFER = "replay_buffer.pkl"
TRAIN_STATE = "train_state.pkl"
DEMOS = "demonstrations.npz"
EPISODES_CSV = "episodes.csv"
LEARNING_CURVE = "learning_curve.png"

CSV_COLUMNS = ("episode", "reward", "scaled_reward", "length", "outcome", "mean_speed_mps",
               "distance_m", "route_length_m", "env_steps", "wall_s")
"""episodes.csv: episode (1-based); reward: the paper's episode reward (sum over physics
ticks); scaled_reward: the reward the agent learned from (wrappers.RewardScale); length: agent
steps; outcome: goal/departure/collision/timeout; mean_speed_mps: distance along the route /
time; distance_m: progress along the route; env_steps: agent steps so far in the run; wall_s:
training wall time so far."""

MOVING_AVERAGE_EPISODES = 20
"""Window of the learning curve's moving average."""


@dataclass(frozen=True)
class AgentConfig:
    """How the DDPG driver is trained. Each field says whether the number is the paper's."""

    town: str = "town01"
    """Train town (paper: Town 1)."""
    episodes: int = 500
    """Training episodes (paper: 500)."""
    seed: int = 0
    """Seeds routes, start speeds, exploration noise, network init and replay sampling."""
    actor_lr: float = 1e-4
    """Actor Adam learning rate (paper Table II)."""
    critic_lr: float = 1e-3
    """Critic Adam learning rate (paper Table II)."""
    tau: float = 0.001
    """Soft target update theta' <- tau theta + (1 - tau) theta' (paper Table II)."""
    buffer_size: int = 100_000
    """Replay buffer capacity in transitions (paper Table II)."""
    batch_size: int = 32
    """Minibatch size per gradient step (paper Table II)."""
    gamma: float = 0.99
    """Discount per agent step (paper Table II; an agent step is `action_repeat` ticks)."""
    noise_sigma: float = 0.2
    """Std of the Gaussian exploration noise added to each action component, in action units
    (actions lie in [-1, 1]). Not the paper's: it writes a_t = mu(s_t) + N_t, N unnamed."""
    learning_starts: int = 1000
    """Agent steps of uniform-random actions that fill the buffer before the first gradient
    step. Not the paper's."""
    gradient_steps: int = 1
    """Gradient steps per agent step after `learning_starts` (DDPG's usual one)."""
    net_arch: tuple[int, ...] = (64, 64)
    """Hidden layer widths of actor and critic (ReLU). Not the paper's (it does not say; SB3's
    default (400, 300) costs twice the time per step here)."""
    action_repeat: int = 3
    """Physics ticks (1/30 s) each action is held: the agent acts at 10 Hz. Not the paper's."""
    reward_scale: float = 1.0 / 3.0
    """Factor on the paper's per-tick shaping reward; the -200/+100 terminal rewards are kept.
    1/3 = 1/action_repeat: an agent step (3 ticks) earns the paper's per-step reward once, as
    their mean, not three times over. (The prototype's 1/30, a reward per second, made a
    departure's -200 outweigh 200 m of driving: the agent learned to stop; see module doc.)"""
    route_min_m: float = 200.0
    """Shortest training route (m); evaluation uses EnvConfig's default range."""
    route_max_m: float = 2000.0
    """Longest training route (m)."""
    checkpoint_every: int = 50
    """Episodes between checkpoints (one is also written on Ctrl-C and at the end)."""
    torch_threads: int = 1
    """Torch intra-op threads while training (small networks: one thread is fastest)."""
    traffic: str = "none"
    """Traffic preset of the training town (none, light, busy). In traffic the observation
    adds the hazard features and crossing a stop line on red ends the episode (-200, as a
    collision; `EnvConfig.red_light_ends_episode`). Not the paper's (its towns are empty)."""
    demo_steps: int = 0
    """Agent steps of the expert driver (`whydrive.agent.expert`) put into the replay buffer
    before training, as DDPG from demonstrations does (Vecerik et al. 2017): in traffic,
    where exploration noise alone rarely finds out that a red light means waiting. Not the
    paper's."""
    bc_steps: int = 0
    """Gradient steps fitting the actor to the demonstrations' actions (mean squared error,
    batch 256) before training: the actor starts out driving like the expert (Nair et al.
    2018's demonstration loss, applied up front). Not the paper's."""
    bc_alpha: float = 0.0
    """With demonstrations: keep the actor near them while it learns (TD3+BC's actor loss,
    `TwoRateDDPG.set_demonstrations`; 2.5 is TD3+BC's), 0 for DDPG's own loss. Not the
    paper's."""
    critic_warmup_steps: int = 0
    """Gradient steps of the critic alone on the demonstrations before training (its
    targets follow at tau 0.05), so that the first actor updates follow a critic that has
    seen what the expert's driving earns. Not the paper's."""
    dagger: bool = False
    """With demonstrations and bc_alpha: the expert rides along in every training episode,
    and its action on each state the agent reaches joins the demonstrations the BC term
    samples (DAgger, Ross et al. 2011): the BC term then covers the states the agent's own
    mistakes lead to, which the expert's drives never visit. Not the paper's."""
    polish_steps: int = 0
    """After the last episode: gradient steps (batch 256, Adam at `polish_lr`) fitting the
    actor to the demonstrations (with `dagger`, every state the agent reached, labelled by
    the expert), each sample's squared error weighted by 1 + `polish_weight` |error| so
    that the rare states it gets most wrong (braking late behind a queue) count. Measured
    in busy traffic (`benchmarks/agent_refit.py`): the TD3+BC actor after 200 episodes 86%
    of 50 town02 routes; a fresh actor fitted to the final run's labels 84% with plain
    squared error, 94% weighted. Counted in the training time. Not the paper's."""
    polish_weight: float = 10.0
    """The polish's error weighting (see `polish_steps`)."""
    polish_lr: float = 3e-4
    """The polish's Adam learning rate."""
    polish_ema: float = 0.0
    """With a value in (0, 1): the polished actor is the exponential moving average of its
    weights over the polish's steps (decay `polish_ema`; Polyak averaging), not the last
    step's weights, whose noise decides the rare sharp states the bars hinge on."""
    polish_rounds: int = 0
    """With `dagger`, after the polish: DAgger rounds on the polished actor itself. Each
    drives `polish_round_episodes` training routes without noise or learning, the expert
    labels every state it reaches, and the actor is refit for `polish_round_steps` more steps
    (the polish's loss, rate and averaging). The TD3+BC actor's states, which the polish
    learns from, are not the ones the polished actor gets itself into (creeping up to half a
    metre behind a stopped car, then moving off at green). The round's labels stay out of
    the run's demonstrations, so polishing again gives the same actor. Measured on
    `models/agent-traffic`'s run: 92% of the town02 busy routes 0-99 without rounds, 97%
    with 3 of 30 routes. Not the paper's."""
    polish_round_episodes: int = 30
    polish_round_steps: int = 10000
    polish_fresh: bool = False
    """Re-initialise the actor before the polish (from the run's seed): the final actor is
    then a function of the labelled states alone, not of the path TD3+BC took, so that a
    resumed run polished again gets the same actor as one that polished once."""
    init_from: str | None = None
    """An agent directory to start from (e.g. models/agent-town01, trained without traffic):
    its weights for the paper's state are copied, those of the new hazard inputs start at 0,
    so the agent begins driving as that one did and learns what the traffic asks. Not the
    paper's."""

    def __post_init__(self) -> None:
        if self.bc_alpha < 0 or (self.bc_alpha and not self.demo_steps):
            raise ValueError("AgentConfig.bc_alpha must be >= 0 and needs demo_steps > 0")
        for name in ("demo_steps", "bc_steps", "critic_warmup_steps"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 0:
                raise ValueError(f"AgentConfig.{name} must be a whole number >= 0, got {v!r}")
        if self.dagger and not self.bc_alpha:
            raise ValueError("AgentConfig.dagger adds to the demonstrations of the BC term: it "
                             "needs bc_alpha > 0")
        if not isinstance(self.polish_steps, int) or self.polish_steps < 0 or (
                self.polish_steps and not self.bc_alpha):
            raise ValueError("AgentConfig.polish_steps must be a whole number >= 0 and needs "
                             "the demonstrations of the BC term (bc_alpha > 0)")
        if not self.polish_weight >= 0 or not self.polish_lr > 0 or \
                not 0 <= self.polish_ema < 1:
            raise ValueError(f"AgentConfig.polish_weight must be >= 0, polish_lr > 0 and "
                             f"polish_ema in [0, 1), got {self.polish_weight!r}, "
                             f"{self.polish_lr!r} and {self.polish_ema!r}")
        for name in ("polish_rounds", "polish_round_episodes", "polish_round_steps"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 0:
                raise ValueError(f"AgentConfig.{name} must be a whole number >= 0, got {v!r}")
        if self.polish_rounds and not (self.polish_steps and self.dagger):
            raise ValueError("AgentConfig.polish_rounds follow the polish and label with the "
                             "expert: they need polish_steps > 0 and dagger")
        if (self.bc_steps or self.critic_warmup_steps) and not self.demo_steps:
            raise ValueError("AgentConfig.bc_steps and critic_warmup_steps need demonstrations "
                             "(demo_steps > 0)")
        positive = ("episodes", "actor_lr", "critic_lr", "tau", "buffer_size", "batch_size",
                    "action_repeat", "reward_scale", "route_min_m", "checkpoint_every",
                    "torch_threads", "gradient_steps")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"AgentConfig.{name} must be positive, got "
                                 f"{getattr(self, name)!r}")
        if not 0 < self.gamma <= 1:
            raise ValueError(f"AgentConfig.gamma must lie in (0, 1], got {self.gamma!r}")
        if self.noise_sigma < 0 or self.learning_starts < 0:
            raise ValueError("AgentConfig.noise_sigma and learning_starts must not be negative")
        if self.route_max_m <= self.route_min_m:
            raise ValueError(f"AgentConfig.route_max_m ({self.route_max_m}) must exceed "
                             f"route_min_m ({self.route_min_m})")
        if not self.net_arch or any(int(w) < 1 for w in self.net_arch):
            raise ValueError(f"AgentConfig.net_arch must list positive widths, got "
                             f"{self.net_arch!r}")
        if self.traffic not in ("none", "light", "busy"):
            raise ValueError(f"AgentConfig.traffic is {self.traffic!r}, expected none, light "
                             f"or busy")

    def env_config(self) -> EnvConfig:
        """The training env: default EnvConfig but for the action repeat, route range and
        traffic."""
        return EnvConfig(action_repeat=self.action_repeat, route_min_m=self.route_min_m,
                         route_max_m=self.route_max_m, traffic=self.traffic,
                         red_light_ends_episode=self.traffic != "none")


class TrainingInterrupted(KeyboardInterrupt):
    """Ctrl-C during `train_agent`: a checkpoint was written; `resume=True` continues it."""

    def __init__(self, out_dir: Path, episodes_done: int) -> None:
        super().__init__(f"training interrupted after {episodes_done} episodes; checkpoint in "
                         f"{out_dir} (resume to continue)")
        self.out_dir = out_dir
        self.episodes_done = episodes_done


@dataclass
class _Progress:
    episodes_done: int = 0
    env_steps: int = 0
    wall_s: float = 0.0
    episode_start_rng: dict | None = None
    """The env RNG state from which the next episode's route is drawn."""
    polish_rounds: list | None = None
    """`dagger_on_polished`'s report of the last polish (not part of the checkpoint)."""


# ---- files --------------------------------------------------------------------------------


def _replace(tmp: Path, final: Path) -> None:
    os.replace(tmp, final)


def _write_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    _replace(tmp, path)


def read_agent_json(model_dir: str | Path) -> dict:
    """agent.json of a run or model directory, checked for its format version."""
    path = Path(model_dir) / AGENT_JSON
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no agent.json; expected a directory written by "
                                f"train_agent or export_agent")
    meta = json.loads(path.read_text())
    if meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{path}: field 'format_version' is {meta.get('format_version')!r}, "
                         f"expected {FORMAT_VERSION}")
    return meta


def agent_config_from_json(meta: dict, where: str = AGENT_JSON) -> AgentConfig:
    return from_dict(AgentConfig, meta["config"], where=f"{where}: config")


def _agent_json(config: AgentConfig, progress: _Progress, status: str) -> dict:
    env_cfg = config.env_config()
    return {
        "format_version": FORMAT_VERSION,
        "type": "whydrive.agent.ddpg",
        "seed": config.seed,
        "config": to_dict(config),
        "env_config": to_dict(env_cfg),
        "observation_scaling": to_dict(ObservationScaling.for_env(env_cfg)),
        "status": status,
        "episodes_done": progress.episodes_done,
        "env_steps": progress.env_steps,
        "wall_s": round(progress.wall_s, 2),
        **({"polish_rounds": progress.polish_rounds} if progress.polish_rounds else {}),
        "versions": {"stable_baselines3": stable_baselines3.__version__,
                     "torch": th.__version__, "numpy": np.__version__},
        "files": {"model": MODEL_ZIP, "episodes": EPISODES_CSV, "curve": LEARNING_CURVE},
    }


def _csv_header(config: AgentConfig) -> str:
    return (f"# whydrive agent episodes format_version={FORMAT_VERSION} seed={config.seed} "
            f"town={config.town} config={AGENT_JSON}\n")


def read_episodes(run_dir: str | Path) -> list[dict[str, Any]]:
    """The rows of a run's episodes.csv, typed."""
    path = Path(run_dir) / EPISODES_CSV
    with path.open(newline="") as fh:
        first = fh.readline()
        if f"format_version={FORMAT_VERSION}" not in first:
            raise ValueError(f"{path}: first line {first.strip()!r} does not name "
                             f"format_version={FORMAT_VERSION}")
        rows = list(csv.DictReader(fh))
    ints = {"episode", "length", "env_steps"}
    out = []
    for row in rows:
        out.append({k: (v if k == "outcome" else int(v) if k in ints else float(v))
                    for k, v in row.items()})
    return out


def _start_csv(path: Path, config: AgentConfig, keep_rows: int) -> None:
    """Start episodes.csv afresh, keeping its first `keep_rows` episodes (on resume)."""
    rows: list[list[str]] = []
    if keep_rows and path.is_file():
        with path.open(newline="") as fh:
            fh.readline()
            reader = csv.reader(fh)
            next(reader, None)
            rows = [r for r in reader if r][:keep_rows]
        if len(rows) < keep_rows:
            raise ValueError(f"{path}: holds {len(rows)} episodes, the checkpoint {keep_rows}")
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w", newline="") as fh:
        fh.write(_csv_header(config))
        w = csv.writer(fh)
        w.writerow(CSV_COLUMNS)
        w.writerows(rows)
    _replace(tmp, path)


def plot_learning_curve(rows: list[dict[str, Any]], path: str | Path, config: AgentConfig
                        ) -> Path:
    """Episode reward against episode with a moving average (the paper's figure), as PNG."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    path = Path(path)
    ep = np.array([r["episode"] for r in rows], dtype=float)
    rew = np.array([r["reward"] for r in rows], dtype=float)
    fig = Figure(figsize=(7, 4), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    ax.plot(ep, rew, lw=0.6, color="0.6", label="episode reward")
    if len(rew):
        w = min(MOVING_AVERAGE_EPISODES, len(rew))
        ma = np.convolve(rew, np.ones(w) / w, mode="valid")
        ax.plot(ep[w - 1:], ma, lw=2.0, color="C0", label=f"moving average ({w} episodes)")
        goal = np.array([r["outcome"] == "goal" for r in rows])
        ax.plot(ep[goal], rew[goal], ".", ms=3, color="C2", label="reached the goal")
    ax.set_xlabel("episode")
    ax.set_ylabel("episode reward (paper's reward)")
    ax.set_title(f"DDPG on {config.town}, seed {config.seed}")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    tmp = path.with_name(path.name + ".tmp")
    meta = {"Title": "whydrive agent learning curve",
            "Description": json.dumps({"format_version": FORMAT_VERSION, "seed": config.seed,
                                       "config": to_dict(config)})}
    fig.savefig(tmp, format="png", metadata=meta)
    _replace(tmp, path)
    return path


# ---- RNG state ----------------------------------------------------------------------------


def _generator(state: dict) -> np.random.Generator:
    bit = getattr(np.random, state["bit_generator"])()
    bit.state = state
    return np.random.Generator(bit)


def _save_demos(out_dir: Path, observations: np.ndarray, actions: np.ndarray) -> None:
    # Uncompressed: DAgger's demonstrations grow to hundreds of MB, and are saved at every
    # checkpoint.
    tmp = out_dir / "demonstrations.tmp.npz"
    np.savez(tmp, observations=observations, actions=actions)
    _replace(tmp, out_dir / DEMOS)


def _save_checkpoint(out_dir: Path, model: TwoRateDDPG, config: AgentConfig,
                     progress: _Progress, explore_rng: np.random.Generator, status: str) -> None:
    tmp = out_dir / "model.tmp.zip"
    model.num_timesteps = progress.env_steps
    model.save(tmp)
    _replace(tmp, out_dir / MODEL_ZIP)
    tmp = out_dir / "replay_buffer.tmp.pkl"
    model.save_replay_buffer(tmp)
    _replace(tmp, out_dir / REPLAY_BUFFER)
    state = {
        "format_version": FORMAT_VERSION,
        "seed": config.seed,
        "config": to_dict(config),
        "episodes_done": progress.episodes_done,
        "env_steps": progress.env_steps,
        "wall_s": progress.wall_s,
        "episode_start_rng": progress.episode_start_rng,
        "explore_rng": explore_rng.bit_generator.state,
        "numpy_global_rng": np.random.get_state(),
        "torch_rng": th.get_rng_state().numpy(),
    }
    if config.dagger and model.demos is not None:
        _save_demos(out_dir, *model.demos.arrays())
    tmp = out_dir / (TRAIN_STATE + ".tmp")
    with tmp.open("wb") as fh:
        pickle.dump(state, fh)
    _replace(tmp, out_dir / TRAIN_STATE)
    plot_learning_curve(read_episodes(out_dir), out_dir / LEARNING_CURVE, config)
    _write_text(out_dir / AGENT_JSON, json.dumps(_agent_json(config, progress, status), indent=2))


RESUME_MAY_CHANGE = ("episodes", "checkpoint_every", "torch_threads", "polish_steps",
                     "polish_weight", "polish_lr", "polish_ema", "polish_fresh",
                     "polish_rounds", "polish_round_episodes", "polish_round_steps")
"""AgentConfig fields a resumed run may change: none of them changes what is learned in the
episodes already driven (the polish comes after the last one)."""


def _check_resume_config(stored: AgentConfig, config: AgentConfig, where: Path) -> None:
    for f in fields(AgentConfig):
        if f.name in RESUME_MAY_CHANGE:
            continue
        a, b = getattr(stored, f.name), getattr(config, f.name)
        if a != b:
            raise ValueError(f"{where}: cannot resume with {f.name}={b!r}; the run was started "
                             f"with {f.name}={a!r}")


# ---- training -----------------------------------------------------------------------------


def make_training_env(config: AgentConfig) -> RewardScale:
    """The env the agent learns in: TownDriveEnv, observation scaling, reward scaling."""
    env_cfg = config.env_config()
    env = TownDriveEnv(config.town, env_cfg)
    return RewardScale(ObservationScale(env, ObservationScaling.for_env(env_cfg)),
                       config.reward_scale)


def _new_model(config: AgentConfig, env: RewardScale) -> TwoRateDDPG:
    return TwoRateDDPG(
        "MlpPolicy", env,
        actor_learning_rate=config.actor_lr, critic_learning_rate=config.critic_lr,
        buffer_size=config.buffer_size, learning_starts=config.learning_starts,
        batch_size=config.batch_size, tau=config.tau, gamma=config.gamma,
        gradient_steps=config.gradient_steps,
        policy_kwargs={"net_arch": [int(w) for w in config.net_arch]},
        seed=config.seed, device="cpu", verbose=0,
    )


def warm_start(model: TwoRateDDPG, init_dir: str | Path) -> None:
    """Copy a trained agent's weights into `model`, whose observation may be longer (the
    hazard features after the paper's state): the first layer's weights for the inputs both
    share are copied, for the new inputs set to 0 (the critic's action inputs, which follow
    the observation, move along); every other layer is copied as it is."""
    init_dir = Path(init_dir)
    src = TwoRateDDPG.load(init_dir / MODEL_ZIP, device="cpu", buffer_size=1)
    n_old = src.observation_space.shape[0]
    n_new = model.observation_space.shape[0]
    if n_new < n_old:
        raise ValueError(f"{init_dir}: the agent observes {n_old} numbers, more than the "
                         f"{n_new} of this training env")
    for name in ("actor", "actor_target", "critic", "critic_target"):
        dst_sd = getattr(model.policy, name).state_dict()
        src_sd = getattr(src.policy, name).state_dict()
        if set(dst_sd) != set(src_sd):
            raise ValueError(f"{init_dir}: its {name} has other layers than this config's "
                             f"(net_arch must match)")
        out = {}
        for key, w in dst_sd.items():
            v = src_sd[key]
            if v.shape == w.shape:
                out[key] = v.clone()
                continue
            if v.dim() != 2 or v.shape[0] != w.shape[0] or \
                    w.shape[1] - v.shape[1] != n_new - n_old:
                raise ValueError(f"{init_dir}: its {name} layer {key} is {tuple(v.shape)}, "
                                 f"this config's {tuple(w.shape)} (net_arch must match)")
            new = th.zeros_like(w)
            new[:, :n_old] = v[:, :n_old]
            new[:, n_new:] = v[:, n_old:]  # the critic's action inputs
            out[key] = new
        getattr(model.policy, name).load_state_dict(out)


def collect_demonstrations(env: RewardScale, model: TwoRateDDPG, steps: int
                           ) -> tuple[np.ndarray, np.ndarray]:
    """Drive the expert in the training env (its own routes, drawn from the env's RNG) for
    `steps` agent steps; every transition goes into the model's replay buffer as training
    transitions do. Returns the (scaled) observations and the expert's actions."""
    from whydrive.agent.expert import ExpertDriver

    base: TownDriveEnv = env.unwrapped
    expert = ExpertDriver(base.config)
    divisors = ObservationScaling.for_env(base.config).divisors()
    buffer = model.replay_buffer
    observations, actions = [], []
    done = True
    obs = None
    for _ in range(steps):
        if done:
            obs, _ = env.reset()
            expert.reset()
        action = expert.act(obs * divisors).astype(np.float32)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        buffer.add(obs[None], next_obs[None], action[None], np.array([reward]),
                   np.array([terminated or truncated]),
                   [{"TimeLimit.truncated": truncated and not terminated}])
        observations.append(obs)
        actions.append(action)
        obs, done = next_obs, terminated or truncated
    return np.array(observations), np.array(actions)


def pretrain_on_demonstrations(model: TwoRateDDPG, observations: np.ndarray,
                               actions: np.ndarray, bc_steps: int, critic_steps: int,
                               rng: np.random.Generator, batch: int = 256) -> dict:
    """Fit the actor to the demonstrations (`bc_steps`), then the critic alone to the replay
    buffer under that actor (`critic_steps`); targets are copied at the end. Returns the
    last losses."""
    import torch.nn.functional as F
    from stable_baselines3.common.utils import polyak_update

    out = {}
    if bc_steps:
        out["bc_loss"] = fit_actor(model, Demonstrations(observations, actions), bc_steps,
                                   rng, F.mse_loss, lr=1e-3, batch=batch)
    for _ in range(critic_steps):
        d = model.replay_buffer.sample(model.batch_size, env=model._vec_normalize_env)
        out["critic_loss"] = model.critic_step(d)
        polyak_update(model.critic.parameters(), model.critic_target.parameters(), 0.05)
    if critic_steps:
        model.critic_target.load_state_dict(model.critic.state_dict())
    return out


def train_agent(config: AgentConfig, out_dir: str | Path, resume: bool = False,
                progress: bool = True) -> Path:
    """Train DDPG for `config.episodes` episodes on random routes; return the run directory.

    With `resume`, continue the checkpoint in `out_dir` (the same config but for
    `RESUME_MAY_CHANGE`: `episodes` may grow). Without it, `out_dir` must not hold a run
    already. Ctrl-C writes a checkpoint and raises `TrainingInterrupted`. The run directory
    is loadable by `load_agent_policy`.
    """
    out_dir = Path(out_dir)
    if not resume and (out_dir / AGENT_JSON).exists():
        raise FileExistsError(f"{out_dir}: already holds a training run; resume it or choose "
                              f"another directory")
    if resume and not (out_dir / TRAIN_STATE).is_file():
        raise FileNotFoundError(f"{out_dir}: no checkpoint ({TRAIN_STATE}) to resume from")
    out_dir.mkdir(parents=True, exist_ok=True)

    threads = th.get_num_threads()
    th.set_num_threads(config.torch_threads)
    th.set_flush_denormal(True)
    # SIGTERM (a scheduler's stop, `kill`; background jobs ignore Ctrl-C) checkpoints as
    # Ctrl-C does.
    import signal
    import threading

    def _stop(signum, frame):
        raise KeyboardInterrupt

    main = threading.current_thread() is threading.main_thread()
    old_term = signal.signal(signal.SIGTERM, _stop) if main else None
    try:
        return _train(config, out_dir, resume, progress)
    finally:
        th.set_num_threads(threads)
        if main:
            signal.signal(signal.SIGTERM, old_term)


def _train(config: AgentConfig, out_dir: Path, resume: bool, show: bool) -> Path:
    env = make_training_env(config)
    try:
        return _train_in(env, config, out_dir, resume, show)
    finally:
        env.close()  # in traffic: SUMO (libsumo allows one simulation per process)


def _train_in(env: RewardScale, config: AgentConfig, out_dir: Path, resume: bool,
              show: bool) -> Path:
    from tqdm.auto import tqdm

    base_env: TownDriveEnv = env.unwrapped
    if resume:
        meta = read_agent_json(out_dir)
        _check_resume_config(agent_config_from_json(meta, str(out_dir / AGENT_JSON)), config,
                             out_dir)
        with (out_dir / TRAIN_STATE).open("rb") as fh:
            state = pickle.load(fh)
        if state.get("format_version") != FORMAT_VERSION:
            raise ValueError(f"{out_dir / TRAIN_STATE}: format_version "
                             f"{state.get('format_version')!r}, expected {FORMAT_VERSION}")
        if state["episodes_done"] > config.episodes:
            raise ValueError(f"{out_dir}: the run has {state['episodes_done']} episodes already; "
                             f"resume needs episodes >= that, got {config.episodes}")
        model = TwoRateDDPG.load(out_dir / MODEL_ZIP, env=env, device="cpu")
        model.load_replay_buffer(out_dir / REPLAY_BUFFER)
        if config.bc_alpha > 0 and (out_dir / DEMOS).is_file():
            demos = np.load(out_dir / DEMOS)
            model.set_demonstrations(demos["observations"], demos["actions"],
                                     config.bc_alpha, config.seed + state["episodes_done"])
        prog = _Progress(state["episodes_done"], state["env_steps"], state["wall_s"],
                         state["episode_start_rng"])
        explore_rng = _generator(state["explore_rng"])
        np.random.set_state(state["numpy_global_rng"])
        th.set_rng_state(th.from_numpy(state["torch_rng"]))
        base_env.np_random = _generator(prog.episode_start_rng)
        _start_csv(out_dir / EPISODES_CSV, config, keep_rows=prog.episodes_done)
    else:
        model = _new_model(config, env)
        if config.init_from:
            warm_start(model, config.init_from)
        prog = _Progress()
        explore_rng = np.random.default_rng(np.random.SeedSequence([config.seed, 1]))
        base_env.np_random, _ = seeding.np_random(config.seed)  # what reset(seed=) does
        if config.demo_steps:
            t_demo = time.perf_counter()
            demo_obs, demo_act = collect_demonstrations(env, model, config.demo_steps)
            pretrain_on_demonstrations(
                model, demo_obs, demo_act, config.bc_steps, config.critic_warmup_steps,
                np.random.default_rng(np.random.SeedSequence([config.seed, 2])))
            if config.bc_alpha > 0:
                model.set_demonstrations(demo_obs, demo_act, config.bc_alpha, config.seed)
                _save_demos(out_dir, demo_obs, demo_act)
            # Set-up time counts as training time.
            prog.wall_s = time.perf_counter() - t_demo
        prog.episode_start_rng = copy.deepcopy(base_env.np_random.bit_generator.state)
        _start_csv(out_dir / EPISODES_CSV, config, keep_rows=0)
    model.set_logger(configure(None, [""]))
    actor, buffer = model.actor, model.replay_buffer
    expert = divisors = None
    if config.dagger:
        from whydrive.agent.expert import ExpertDriver

        expert = ExpertDriver(base_env.config)
        divisors = ObservationScaling.for_env(base_env.config).divisors()
    sigma, starts = config.noise_sigma, config.learning_starts
    recent: list[bool] = [r["outcome"] == "goal" for r in read_episodes(out_dir)][-20:]

    bar = tqdm(total=config.episodes, initial=prog.episodes_done, unit="ep", disable=not show,
               desc=f"DDPG {config.town}", dynamic_ncols=True)
    t0 = time.perf_counter() - prog.wall_s
    csv_fh = (out_dir / EPISODES_CSV).open("a", newline="")
    writer = csv.writer(csv_fh)
    try:
        while prog.episodes_done < config.episodes:
            obs, info = env.reset()
            if expert is not None:
                expert.reset()
            scaled_return, steps = 0.0, 0
            while True:
                if expert is not None:
                    model.add_demonstration(obs, expert.act(obs * divisors))
                if prog.env_steps < starts:
                    action = explore_rng.uniform(-1.0, 1.0, 2)
                else:
                    with th.no_grad():
                        mu = actor(th.as_tensor(obs[None])).numpy()[0]
                    action = np.clip(mu + explore_rng.normal(0.0, sigma, 2), -1.0, 1.0)
                action = action.astype(np.float32)
                next_obs, reward, terminated, truncated, info = env.step(action)
                buffer.add(obs[None], next_obs[None], action[None], np.array([reward]),
                           np.array([terminated or truncated]),
                           [{"TimeLimit.truncated": truncated and not terminated}])
                prog.env_steps += 1
                steps += 1
                scaled_return += reward
                obs = next_obs
                if prog.env_steps > max(starts, config.batch_size):
                    model.num_timesteps = prog.env_steps
                    model.train(gradient_steps=config.gradient_steps,
                                batch_size=config.batch_size)
                if terminated or truncated:
                    break
            prog.wall_s = time.perf_counter() - t0
            t_s = info["t_s"]
            outcome = info["outcome"]
            row = (prog.episodes_done + 1, round(base_env.episode_reward, 3),
                   round(scaled_return, 3),
                   steps, outcome, round(info["progress_m"] / t_s if t_s else 0.0, 3),
                   round(info["progress_m"], 2), round(info["route_length_m"], 2),
                   prog.env_steps, round(prog.wall_s, 2))
            writer.writerow(row)
            csv_fh.flush()
            # The episode counts once its row is written; the env RNG now holds the next route.
            prog.episodes_done += 1
            prog.episode_start_rng = copy.deepcopy(base_env.np_random.bit_generator.state)
            recent = [*recent, outcome == "goal"][-20:]
            bar.update(1)
            bar.set_postfix(reward=f"{base_env.episode_reward:.0f}", outcome=outcome,
                            success20=f"{np.mean(recent):.0%}", steps=prog.env_steps)
            if prog.episodes_done % config.checkpoint_every == 0 and \
                    prog.episodes_done < config.episodes:
                _save_checkpoint(out_dir, model, config, prog, explore_rng, "training")
    except KeyboardInterrupt:
        csv_fh.close()
        bar.close()
        prog.wall_s = time.perf_counter() - t0
        # episode_start_rng names the interrupted episode's route: resume drives it again.
        _start_csv(out_dir / EPISODES_CSV, config, keep_rows=prog.episodes_done)
        _save_checkpoint(out_dir, model, config, prog, explore_rng, "interrupted")
        raise TrainingInterrupted(out_dir, prog.episodes_done) from None
    csv_fh.close()
    bar.close()
    if config.polish_steps:
        polish_seed = np.random.SeedSequence([config.seed, 3, prog.episodes_done])
        if config.polish_fresh:
            reset_actor(model, int(polish_seed.generate_state(1)[0]))

        def polish_loss(pred: th.Tensor, target: th.Tensor) -> th.Tensor:
            return weighted_bc_loss(pred, target, config.polish_weight)

        fit_actor(model, model.demos, config.polish_steps, np.random.default_rng(polish_seed),
                  polish_loss, lr=config.polish_lr, ema=config.polish_ema)
        if config.polish_rounds:
            def refit(demos: Demonstrations, r: int) -> float:
                return fit_actor(model, demos, config.polish_round_steps,
                                 np.random.default_rng([config.seed, 4, r]), polish_loss,
                                 lr=config.polish_lr, ema=config.polish_ema)

            # A copy: the rounds' labels stay out of the run's demonstrations. Routes of
            # their own, not the next training episode's.
            prog.polish_rounds = dagger_on_polished(
                env, model, expert, divisors, Demonstrations(*model.demos.arrays()),
                config.polish_rounds, config.polish_round_episodes,
                int(polish_seed.generate_state(2)[1]), refit)
    prog.wall_s = time.perf_counter() - t0
    _save_checkpoint(out_dir, model, config, prog, explore_rng, "complete")
    return out_dir


def export_agent(run_dir: str | Path, dest: str | Path) -> Path:
    """Copy a run's model, agent.json, episodes.csv and learning curve (no replay buffer, no
    RNG state) to `dest`: the small directory `load_agent_policy` needs."""
    run_dir, dest = Path(run_dir), Path(dest)
    read_agent_json(run_dir)
    dest.mkdir(parents=True, exist_ok=True)
    for name in (MODEL_ZIP, EPISODES_CSV, LEARNING_CURVE, AGENT_JSON):
        tmp = dest / (name + ".tmp")
        shutil.copyfile(run_dir / name, tmp)
        _replace(tmp, dest / name)
    return dest

