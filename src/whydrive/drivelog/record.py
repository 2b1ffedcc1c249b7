"""Recording drives: the camera at 30 frames/s plus every tick's state, action and truth,
on local worker processes or Ray (what a drive is: `drivelog.drive_config`; a frame's row:
`drivelog.rows`).

Episode k of a drive uses env seed `seed * 1_000_003 + k` (its route) and, with
appearance "random", `Appearance.random(seed * 1_000_003 + k)` ("wide": `Appearance.wide`
of the same seed), so any episode can be re-driven alone, resumed, or given to any worker
with the same result.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue as queue_mod
import shutil
import time
from pathlib import Path

from whydrive.config import to_dict
from whydrive.drivelog.drive_config import (
    DriveConfig,
    check_drive_config,
    drive_info,
    env_config_of,
    episode_camera,
    make_policy,
)
from whydrive.drivelog.rows import (
    ROW_FIELDS,
    actor_rows,
    frame_causes,
    light_row,
    resized_boxes,
    traffic_row,
)
from whydrive.drivelog.writer import INFO_PATH, DriveLogWriter
from whydrive.paths import new_top as _new_top


class DriveFailed(RuntimeError):
    """A drive worker process failed; the message carries its one-line cause."""

def _check_out(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise ValueError(f"{out}: is a file; expected a drive log directory (new or to resume)")
    if out.is_dir() and not (out / INFO_PATH).exists() and any(out.iterdir()):
        raise ValueError(f"{out}: holds files but no drive log ({INFO_PATH}); expected a new, "
                         f"empty or drive log directory")


def _one_line(e: BaseException) -> str:
    """An exception as one line: type, first line of its message, where it was raised."""
    import traceback

    text = (str(e).splitlines() or [""])[0].strip()
    frames = traceback.extract_tb(e.__traceback__)
    at = f" (at {Path(frames[-1].filename).name}:{frames[-1].lineno})" if frames else ""
    return f"{type(e).__name__}{': ' + text if text else ''}{at}"


def _drive_worker(cfg: DriveConfig, out: str, episodes: list[int], queue) -> None:
    """Drive `episodes` into `out`; reports (episode, frames_done) on `queue`, and on a
    failure ("error", its one-line cause) before exiting with status 1. The cause goes to
    the recorder, which reports it once, instead of a traceback per worker on stderr."""
    try:
        _drive(cfg, out, episodes, queue)
    except KeyboardInterrupt:  # Ctrl-C reaches every worker; the recorder reports it once
        raise SystemExit(130) from None
    except Exception as e:
        queue.put(("error", _one_line(e)))
        # Wait for the message to reach the pipe: exiting at once may lose it.
        queue.close()
        queue.join_thread()
        raise SystemExit(1) from None


class EpisodeRecorder:
    """One process's means of recording episodes of a drive: its env, driver, camera and
    log writer, made once and reused for every episode it is given (local workers and Ray
    tasks alike). Episode k depends only on the config and k, never on what this recorder
    recorded before, so any split of episodes over processes gives the same drive."""

    def __init__(self, cfg: DriveConfig, out: str | Path) -> None:
        os.environ.setdefault("OMP_NUM_THREADS", "1")
        import torch

        torch.set_num_threads(1)
        from whydrive.agent.causes import LongitudinalLabeller, probe_for
        from whydrive.env.town_env import TownDriveEnv
        from whydrive.world.town import Town

        self.cfg, self.out = cfg, Path(out)
        self.town = Town.named(cfg.town)
        self.env = TownDriveEnv(self.town, env_config_of(cfg))
        self.policy, self._reset_policy = make_policy(cfg)(self.env.config)
        self.probe = probe_for(self.policy)
        self.labeller = LongitudinalLabeller(self.env.config.dt_s)
        self.writer = DriveLogWriter(self.out, drive_info(cfg), jpeg_quality=cfg.jpeg_quality,
                                     frames=cfg.frames)
        self.camera = None

    def record(self, k: int, progress=None) -> dict:
        """Drive and write episode `k`; `progress(frames_done)` is called every simulated
        second and may return False to stop (the episode is then left unfinished, so a
        rerun redoes it). Returns the episode's record, or None when stopped."""
        cfg, env, writer = self.cfg, self.env, self.writer
        seed = cfg.episode_seed(k)
        self.camera, look = episode_camera(cfg, self.town, k, self.camera)
        camera = self.camera
        from whydrive.sensors.degrade import finish_frame
        obs, info = env.reset(seed=seed)
        self._reset_policy()
        self.labeller.reset()
        writer.start_episode(k)
        every = max(1, round(30 / cfg.fps))
        size, rendered = (cfg.width, cfg.height), (camera.width, camera.height)
        reward, tick = 0.0, 0
        pose = before = (info["x"], info["y"], info["yaw"])
        while True:
            longitudinal = self.labeller.update(info["speed_mps"])
            pose = (info["x"], info["y"], info["yaw"])
            if tick % every == 0:
                row = {"tick": tick, "reward": reward, **{f: info[f] for f in ROW_FIELDS},
                       **frame_causes(self.probe, obs, info, longitudinal, env.config)}
                scene = () if env.traffic is None else (
                    env.traffic.actors(), env.traffic.lights(), env.traffic.crossings)
                # Blur: the same scene from the previous tick's pose (the ego's own motion).
                previous = (camera.render(*before, *scene) if look.motion_blur > 0 else None)
                if env.traffic is None:
                    writer.add_frame(finish_frame(camera.render(*pose), look, size, previous),
                                     row)
                else:
                    cap = camera.capture(*pose, *scene)
                    row.update(traffic_row(info))
                    row.update(light_row(cap.lights, int(info["light_id"]), rendered, size))
                    boxes = cap.actors if rendered == size else resized_boxes(
                        cap.actors, rendered, size)
                    writer.add_frame(finish_frame(cap.image, look, size, previous), row,
                                     actor_rows(boxes, info, scene[0].colour))
            before = pose
            action = self.policy(obs)
            obs, reward, terminated, truncated, info = env.step(action)
            tick += 1
            if terminated or truncated:
                break
            if tick % 30 == 0 and progress is not None and progress(tick // every) is False:
                return None  # `close()` ends the unfinished episode's video
        return writer.save_episode({"outcome": info["outcome"], "seed": seed,
                                    "route_length_m": info["route_length_m"],
                                    "driven_m": info["progress_m"], "ticks": tick,
                                    "episode_reward": env.episode_reward,
                                    "appearance": to_dict(look)})

    def close(self) -> None:
        self.writer.finalize()
        if self.camera is not None:
            self.camera.close()
            self.camera = None
        self.env.close()


def _drive(cfg: DriveConfig, out: str, episodes: list[int], queue) -> None:
    rec = EpisodeRecorder(cfg, out)
    parent = os.getppid()

    def progress(k: int, frames: int) -> bool:
        if os.getppid() != parent:  # the recorder died: stop, leave no orphan
            return False
        queue.put((k, frames))
        return True

    try:
        for k in episodes:
            if rec.record(k, lambda n, k=k: progress(k, n)) is None:
                return
            queue.put((k, -1))
    finally:
        rec.close()


def _failed(out: Path, writer: DriveLogWriter, cause: str, more: int, what: str
            ) -> DriveFailed:
    finished = len(writer.done_episodes()) if out.exists() else 0
    kept = (f"the {finished} finished episode(s) are kept in {out}, rerun to resume"
            if finished else "no episode was finished")
    extra = f" (and {more} more {what}(s))" if more else ""
    return DriveFailed(f"drive {what} failed: {cause}{extra}; {kept}")


def _record_on_ray(cfg: DriveConfig, out: Path, todo: list[int], address: str,
                   progress: bool, new_top: Path | None, writer: DriveLogWriter) -> None:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

    from whydrive.drivelog.cluster import connect, record_on_ray

    started, causes = False, None
    try:
        started = connect(address)
        with Progress(TextColumn("[bold]drive[/] {task.description}"), BarColumn(),
                      MofNCompleteColumn(), TextColumn("{task.fields[frames]} frames"),
                      disable=not progress) as prog:
            task = prog.add_task(f"{cfg.town} ({cfg.driver}, Ray)", total=len(todo),
                                 frames=0)
            causes = record_on_ray(cfg, out, todo, prog, task)
    finally:
        if started:
            import ray

            ray.shutdown()
        if (causes is None or causes) and new_top is not None and not writer.done_episodes():
            shutil.rmtree(new_top, ignore_errors=True)
    if causes:
        raise _failed(out, writer, causes[0], len(causes) - 1, "task")


def record_drives(cfg: DriveConfig, out: str | Path, workers: int = 1,
                  progress: bool = True, check: bool = True, ray: str | None = None) -> dict:
    """Record `cfg.routes` episodes into `out`, skipping those already finished there.

    `ray`: run each episode as a task on a Ray cluster instead of on `workers` local
    processes ("auto" or the cluster's address; `whydrive.drivelog.cluster`); `out` must
    then be a directory every node mounts at the same path.

    Bad inputs raise ValueError before anything is written (`check`: the config, loading
    the agent once; `out`: a file, or a directory of something else). A failed worker
    raises DriveFailed with its cause; a directory this call made is removed again if no
    episode was finished in it."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

    out = Path(out)
    if check:
        check_drive_config(cfg, workers)
    _check_out(out)
    new_top = _new_top(out)
    writer = DriveLogWriter.create(out, drive_info(cfg))
    todo = [k for k in range(cfg.routes) if k not in writer.done_episodes()]
    t0 = time.perf_counter()
    if todo and ray is not None:
        _record_on_ray(cfg, out, todo, ray, progress, new_top, writer)
    elif todo:
        ctx = mp.get_context("spawn")
        queue = ctx.Queue()
        shares = [todo[w::workers] for w in range(min(workers, len(todo)))]
        procs = [ctx.Process(target=_drive_worker, args=(cfg, str(out), share, queue),
                             daemon=True) for share in shares]
        for p in procs:
            p.start()
        done, frames, causes = 0, {}, []
        try:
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
                    if k == "error":
                        causes.append(n)
                    elif n < 0:
                        done += 1
                        prog.advance(task)
                    else:
                        frames[k] = n
                    prog.update(task, frames=sum(frames.values()))
            for p in procs:
                p.join()
            while True:  # a cause sent just before its worker exited
                try:
                    k, n = queue.get_nowait()
                except queue_mod.Empty:
                    break
                if k == "error":
                    causes.append(n)
        finally:
            failed = [p.exitcode for p in procs if p.exitcode]
            if (failed or any(p.is_alive() for p in procs)) and new_top is not None \
                    and not writer.done_episodes():
                for p in procs:
                    p.kill()
                    p.join()
                shutil.rmtree(new_top, ignore_errors=True)
        if failed:
            cause = causes[0] if causes else (
                f"killed by signal {-failed[0]}" if failed[0] < 0 else f"exit code {failed[0]}")
            raise _failed(out, writer, cause, len(failed) - 1, "worker")
    from whydrive.drivelog.reader import DriveLog

    log = DriveLog(out)
    n_frames = sum(r["frames"] for r in log.episodes)
    outcomes = [r["outcome"] for r in log.episodes]
    return {"episodes": len(log.episodes), "frames": n_frames,
            "recorded_now": len(todo), "wall_s": round(time.perf_counter() - t0, 1),
            "success_rate": outcomes.count("goal") / max(len(outcomes), 1), "out": str(out)}
