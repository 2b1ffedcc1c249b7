"""Recording drives: the camera at 30 frames/s plus every tick's state, action and truth.

Episode k of a drive uses env seed `seed * 1_000_003 + k` (its route) and, with
appearance "random", `Appearance.random(seed * 1_000_003 + k)`, so any episode can be
re-driven alone, resumed, or given to any worker with the same result.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue as queue_mod
import time
from dataclasses import dataclass
from pathlib import Path

from whydrive.config import EnvConfig, to_dict
from whydrive.drivelog.writer import DriveLogWriter

ROW_FIELDS = ("maneuver", "lane", "element", "in_junction", "curvature", "curvature_ahead",
              "junction_distance_m", "junction_branch", "prop_left_m", "prop_right_m",
              "speed_mps", "steering", "throttle", "steering_rad", "d_m", "phi_rad", "in_lane",
              "x", "y", "yaw", "t_s", "progress_m", "route_length_m")


@dataclass(frozen=True)
class DriveConfig:
    """What `whydrive drive` records."""

    town: str = "town01"
    driver: str = "agent"
    """agent (needs `model`) or expert."""
    model: str | None = None
    routes: int = 10
    seed: int = 0
    width: int = 640
    height: int = 480
    fps: int = 30
    """Camera rate; the physics runs at 30 Hz, so 30 means a frame every tick."""
    appearance: str = "random"
    """random (a new look per episode, from its seed) or a preset name."""
    jpeg_quality: int = 90
    video: bool = True
    route_min_m: float = 200.0
    route_max_m: float = 2000.0

    def episode_seed(self, k: int) -> int:
        return self.seed * 1_000_003 + k


def _make_policy(cfg: DriveConfig):
    if cfg.driver == "expert":
        from whydrive.agent.expert import expert_policy

        return expert_policy
    if cfg.driver == "agent":
        if not cfg.model:
            raise ValueError("driver 'agent' needs a model directory (--model)")
        from whydrive.agent.policy import load_agent_policy

        return load_agent_policy(cfg.model)
    raise ValueError(f"driver is {cfg.driver!r}, expected agent or expert")


def _drive_worker(cfg: DriveConfig, out: str, episodes: list[int], queue) -> None:
    """Drive `episodes` into `out`; reports (episode, frames_done) on `queue`."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)
    from whydrive.env.town_env import TownDriveEnv
    from whydrive.sensors.appearance import Appearance
    from whydrive.sensors.camera import Camera
    from whydrive.world.town import Town

    town = Town.named(cfg.town)
    env_config = EnvConfig(route_min_m=cfg.route_min_m, route_max_m=cfg.route_max_m)
    env = TownDriveEnv(town, env_config)
    policy, reset = _make_policy(cfg)(env.config)
    writer = DriveLogWriter(Path(out), _info(cfg), jpeg_quality=cfg.jpeg_quality,
                            video=cfg.video)
    camera = None
    every = max(1, round(30 / cfg.fps))
    parent = os.getppid()
    try:
        for k in episodes:
            seed = cfg.episode_seed(k)
            look = (Appearance.random(seed) if cfg.appearance == "random"
                    else Appearance.preset(cfg.appearance))
            # The appearance is baked into the scene's vertex colours: a new look is a new
            # scene (about a second, against minutes of frames per episode).
            if camera is None or camera.appearance != look:
                if camera is not None:
                    camera.close()
                camera = Camera(town, width=cfg.width, height=cfg.height, appearance=look,
                                seed=seed if cfg.appearance == "random" else 0)
            obs, info = env.reset(seed=seed)
            reset()
            writer.start_episode(k)
            reward, tick = 0.0, 0
            while True:
                if tick % every == 0:
                    frame = camera.render(info["x"], info["y"], info["yaw"])
                    writer.add_frame(frame, {"tick": tick, "reward": reward,
                                             **{f: info[f] for f in ROW_FIELDS}})
                action = policy(obs)
                obs, reward, terminated, truncated, info = env.step(action)
                tick += 1
                if terminated or truncated:
                    break
                if tick % 30 == 0:
                    if os.getppid() != parent:  # the recorder died: stop, leave no orphan
                        return
                    queue.put((k, tick // every))
            writer.save_episode({"outcome": info["outcome"], "seed": seed,
                                 "route_length_m": info["route_length_m"],
                                 "driven_m": info["progress_m"], "ticks": tick,
                                 "episode_reward": env.episode_reward,
                                 "appearance": to_dict(look)})
            queue.put((k, -1))
    finally:
        writer.finalize()
        if camera is not None:
            camera.close()


def _info(cfg: DriveConfig) -> dict:
    # The route count is left out: episode k depends only on the seed and k, so a drive
    # can be extended with more routes later.
    config = {k: v for k, v in to_dict(cfg).items() if k != "routes"}
    return {"town": cfg.town, "seed": cfg.seed, "driver": cfg.driver, "model": cfg.model,
            "fps": cfg.fps, "config": config,
            "env_config": to_dict(EnvConfig(route_min_m=cfg.route_min_m,
                                            route_max_m=cfg.route_max_m))}


def record_drives(cfg: DriveConfig, out: str | Path, workers: int = 1,
                  progress: bool = True) -> dict:
    """Record `cfg.routes` episodes into `out`, skipping those already finished there."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

    out = Path(out)
    writer = DriveLogWriter.create(out, _info(cfg))
    todo = [k for k in range(cfg.routes) if k not in writer.done_episodes()]
    t0 = time.perf_counter()
    if todo:
        ctx = mp.get_context("spawn")
        queue = ctx.Queue()
        shares = [todo[w::workers] for w in range(min(workers, len(todo)))]
        procs = [ctx.Process(target=_drive_worker, args=(cfg, str(out), share, queue),
                             daemon=True) for share in shares]
        for p in procs:
            p.start()
        done, frames = 0, {}
        with Progress(TextColumn("[bold]drive[/] {task.description}"), BarColumn(),
                      MofNCompleteColumn(), TextColumn("{task.fields[frames]} frames"),
                      disable=not progress) as prog:
            task = prog.add_task(f"{cfg.town} ({cfg.driver})", total=len(todo), frames=0)
            while done < len(todo):
                if not any(p.is_alive() for p in procs) and queue.empty():
                    break
                try:
                    k, n = queue.get(timeout=1.0)
                except queue_mod.Empty:
                    continue
                if n < 0:
                    done += 1
                    prog.advance(task)
                else:
                    frames[k] = n
                prog.update(task, frames=sum(frames.values()))
        for p in procs:
            p.join()
        failed = [p.exitcode for p in procs if p.exitcode]
        if failed:
            raise RuntimeError(f"{len(failed)} drive worker(s) failed (exit codes {failed}); "
                               f"finished episodes are kept in {out}, rerun to resume")
    from whydrive.drivelog.reader import DriveLog

    log = DriveLog(out)
    n_frames = sum(r["frames"] for r in log.episodes)
    outcomes = [r["outcome"] for r in log.episodes]
    return {"episodes": len(log.episodes), "frames": n_frames,
            "recorded_now": len(todo), "wall_s": round(time.perf_counter() - t0, 1),
            "success_rate": outcomes.count("goal") / max(len(outcomes), 1), "out": str(out)}
