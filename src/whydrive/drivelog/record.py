"""Recording drives: the camera at 30 frames/s plus every tick's state, action and truth.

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
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from whydrive.config import EnvConfig, to_dict
from whydrive.drivelog.writer import FRAME_STORES, INFO_PATH, DriveLogWriter
from whydrive.paths import new_top as _new_top

RANDOM_LOOKS = ("random", "wide")
"""Appearances drawn per episode from its seed."""

DEFAULT_AGENT = "models/agent-town01"
"""`whydrive drive`'s default model, recorded as this string; it is loaded from the
repository's committed agent (`whydrive.paths.AGENT_DIR`) when the working directory has no
such folder, so the default works from anywhere and a drive still resumes under the same
config."""
DEFAULT_TRAFFIC_AGENT = "models/agent-traffic"
"""The same for drives in traffic (`whydrive.paths.TRAFFIC_AGENT_DIR`)."""
CAMERA_FPS = (1, 2, 3, 5, 6, 10, 15, 30)
"""Camera rates a 30 Hz physics can give: a frame every 30 / fps ticks, a whole number."""
MAX_FRAME_SIDE = 8192


class DriveFailed(RuntimeError):
    """A drive worker process failed; the message carries its one-line cause."""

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
    """random (a new look per episode, from its seed), wide (the same, spread wider: road
    surfaces and lines, sky, the camera's mount; `Appearance.wide`) or a preset name."""
    jpeg_quality: int = 90
    frames: str = "video"
    """How the camera frames are stored: video (one H.264 MP4 per episode, frames decoded
    when a dataset is built), jpeg (a JPEG file per frame) or both."""
    route_min_m: float = 200.0
    route_max_m: float = 2000.0
    traffic: str = "none"
    """none, light or busy (`whydrive.world.traffic.config.PRESETS`): with traffic each frame's row
    adds the lights, hazards and rules, every frame gets its actors table, and the frames
    whose longitudinal action needs a reason get their causes (`whydrive.agent.causes`)."""
    far_signals: bool = False
    """In traffic: each light also has a head across the junction (`TrafficConfig.
    far_signals`), which the camera sees from the stop line."""
    pedestrians: int | None = None
    """In traffic: SUMO's walkers, in place of the preset's count (None keeps it)."""
    jaywalkers: int | None = None
    """In traffic: walkers who also cross mid-block, in place of the preset's count (None
    keeps it). Pedestrian causes are rare in a preset's drives (0.7% of busy town01's
    frames), so drives recorded to teach them raise this."""

    def episode_seed(self, k: int) -> int:
        return self.seed * 1_000_003 + k

    def walker_counts(self) -> dict[str, int]:
        """The walker counts that replace the traffic preset's (those not left at None)."""
        return {name: getattr(self, name) for name in WALKER_COUNTS
                if getattr(self, name) is not None}


WALKER_COUNTS = ("pedestrians", "jaywalkers")


def drive_config_of(info: dict, where: str) -> DriveConfig:
    """The DriveConfig a drive log's info records (a version 1 log's `video` flag read as
    the frames it stored: JPEG always, the video too unless --no-video)."""
    from whydrive.config import from_dict

    raw = dict(info.get("config") or {})
    if "video" in raw:
        raw["frames"] = "both" if raw.pop("video") else "jpeg"
    return from_dict(DriveConfig, raw, where=where)


def agent_path(model: str) -> Path:
    """Where the agent of `model` (as recorded) is loaded from: the default string falls back
    to the committed agent when the working directory has no such folder."""
    if model in (DEFAULT_AGENT, DEFAULT_TRAFFIC_AGENT) and not Path(model).exists():
        from whydrive.paths import AGENT_DIR, TRAFFIC_AGENT_DIR

        return AGENT_DIR if model == DEFAULT_AGENT else TRAFFIC_AGENT_DIR
    return Path(model)


def _env_config(cfg: DriveConfig) -> EnvConfig:
    from whydrive.world.traffic.config import traffic_of

    return EnvConfig(route_min_m=cfg.route_min_m, route_max_m=cfg.route_max_m,
                     traffic=traffic_of(cfg.traffic, cfg.far_signals, **cfg.walker_counts()))


def _make_policy(cfg: DriveConfig):
    if cfg.driver == "expert":
        from whydrive.agent.expert import expert_policy

        return expert_policy
    if cfg.driver == "agent":
        if not cfg.model:
            raise ValueError("driver 'agent' needs a model directory (--model)")
        from whydrive.agent.policy import load_agent_policy

        return load_agent_policy(agent_path(cfg.model))
    raise ValueError(f"driver is {cfg.driver!r}, expected agent or expert")


def check_drive_config(cfg: DriveConfig, workers: int = 1) -> None:
    """Refuse, with ValueError in one sentence, a config the workers could not drive: checked
    in the recording process before any directory is made or worker started. The agent is
    loaded once here, so a bad model directory is named now, not inside a worker."""
    def positive_int(name: str, value, low: int = 1, high: int | None = None) -> None:
        if not isinstance(value, int) or isinstance(value, bool) or value < low or (
                high is not None and value > high):
            upto = f" to {high}" if high is not None else " or more"
            raise ValueError(f"{name} is {value!r}, expected an integer of {low}{upto}")

    positive_int("routes", cfg.routes)
    positive_int("seed", cfg.seed, low=0)
    positive_int("workers", workers)
    positive_int("width", cfg.width, high=MAX_FRAME_SIDE)
    positive_int("height", cfg.height, high=MAX_FRAME_SIDE)
    positive_int("jpeg_quality", cfg.jpeg_quality, high=100)
    if cfg.fps not in CAMERA_FPS:
        raise ValueError(f"fps is {cfg.fps!r}, expected one of {', '.join(map(str, CAMERA_FPS))}"
                         f" (a whole number of 30 Hz physics ticks per frame)")
    if not 0 < cfg.route_min_m < cfg.route_max_m:
        raise ValueError(f"route_max_m is {cfg.route_max_m}, expected more than route_min_m "
                         f"({cfg.route_min_m} m, which must be positive)")
    if cfg.appearance not in RANDOM_LOOKS:
        from whydrive.sensors.appearance import Appearance

        Appearance.preset(cfg.appearance)
    if cfg.driver not in ("agent", "expert"):
        raise ValueError(f"driver is {cfg.driver!r}, expected agent or expert")
    if cfg.frames not in FRAME_STORES:
        raise ValueError(f"frames is {cfg.frames!r}, expected video, jpeg or both")
    if cfg.frames != "jpeg" and (cfg.width % 2 or cfg.height % 2):
        raise ValueError(f"the frame size is {cfg.width}x{cfg.height}; H.264 video needs an "
                         f"even width and height (or --frames jpeg)")
    if cfg.traffic not in ("none", "light", "busy"):
        raise ValueError(f"traffic is {cfg.traffic!r}, expected none, light or busy")
    from whydrive.world.town import Town
    from whydrive.world.traffic.config import traffic_of

    for name, count in cfg.walker_counts().items():
        positive_int(name, count, low=0)
    traffic_of(cfg.traffic, cfg.far_signals, **cfg.walker_counts())

    Town.named(cfg.town)
    if cfg.driver == "agent":
        # The driver each worker makes for its env: refuses an env it was not trained for.
        _make_policy(cfg)(_env_config(cfg))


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


def episode_camera(cfg: DriveConfig, town, k: int, camera=None):
    """(camera, appearance) for episode `k`: `camera` itself when its look is the episode's,
    else a new one (the old one closed). The appearance is baked into the scene's vertex
    colours: a new look is a new scene (about a second, against minutes of frames)."""
    from whydrive.sensors.appearance import Appearance
    from whydrive.sensors.camera import Camera

    seed = cfg.episode_seed(k)
    look = (Appearance.random(seed) if cfg.appearance == "random"
            else Appearance.wide(seed) if cfg.appearance == "wide"
            else Appearance.preset(cfg.appearance))
    if camera is None or camera.appearance != look:
        if camera is not None:
            camera.close()
        from whydrive.sensors.degrade import render_size

        width, height = render_size(look, (cfg.width, cfg.height))
        camera = Camera(town, width=width, height=height, appearance=look,
                        seed=seed if cfg.appearance in RANDOM_LOOKS else 0)
    return camera, look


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
        self.env = TownDriveEnv(self.town, _env_config(cfg))
        self.policy, self._reset_policy = _make_policy(cfg)(self.env.config)
        self.probe = probe_for(self.policy)
        self.labeller = LongitudinalLabeller(self.env.config.dt_s)
        self.writer = DriveLogWriter(self.out, _info(cfg), jpeg_quality=cfg.jpeg_quality,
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


def frame_causes(probe, obs, info: dict, longitudinal: str, env_config: EnvConfig) -> dict:
    """A frame's longitudinal action and, where it needs a reason (`EXPLAINED_ACTIONS`), its
    cause by intervention on the driver's policy; else cause "none" and no effects."""
    from whydrive.agent.causes import EXPLAINED_ACTIONS, HAZARDS, cause_actor, causes_of

    row = {"longitudinal_action": longitudinal, "cause_asked": longitudinal in EXPLAINED_ACTIONS}
    if row["cause_asked"]:
        c = causes_of(probe, obs, env_config)
        row.update(cause=c.cause, cause_actor_id=cause_actor(c.cause, info),
                   cause_joint=c.joint, **{f"effect_{h}": c.effects[h] for h in HAZARDS})
    else:
        row.update(cause="none", cause_actor_id=-1, cause_joint=False,
                   **{f"effect_{h}": 0.0 for h in HAZARDS})
    return row


def traffic_row(info: dict) -> dict:
    """The traffic's part of a frame's row: the ego's light, the nearest hazard of each kind
    (distance m, -1 when none; its actor row, -1) and the rules so far."""
    def near(key: str, dist: str) -> tuple[float, int]:
        h = info.get(key)
        return (float(h[dist]), int(h["id"])) if h else (-1.0, -1)

    lead_m, lead_id = near("lead_car", "gap_m")
    ped_m, ped_id = near("pedestrian", "distance_m")
    walker_m, walker_id = near("walker", "distance_m")
    parked_m, parked_id = near("parked_car", "gap_m")
    return {"light_state": info["light_state"], "light_id": int(info["light_id"]),
            "stop_line_m": float(info["stop_line_m"]), "lead_gap_m": lead_m,
            "lead_id": lead_id, "pedestrian_m": ped_m, "pedestrian_id": ped_id,
            "walker_m": walker_m, "walker_id": walker_id, "parked_m": parked_m,
            "parked_id": parked_id, "collision_with": info["collision_with"],
            "red_light_violation": bool(info["red_light_violation"]),
            "red_light_violations": int(info["red_light_violations"]),
            "speed_limit_mps": float(info["speed_limit_mps"]),
            "lateral_accel_mps2": float(info["lateral_accel_mps2"])}


def light_row(lights, light_id: int, rendered: tuple[int, int], size: tuple[int, int]
              ) -> dict:
    """The ego's light's head in the frame (`LightBoxes`, in the pixels of the frame as
    stored): its box, NaN where none is in view (or no light is next), and how many of its
    lamps are seen (0-3). Whether a question about its colour can be answered from the
    frame hangs on these (`whydrive.dataset.scene`)."""
    from whydrive.sensors.degrade import scale_boxes

    box, seen = np.full(4, np.nan), 0
    if 0 <= light_id < len(lights):
        box, seen = np.asarray(lights.box[light_id], dtype=np.float64), int(
            lights.lamps_seen[light_id])
        if rendered != size and not np.isnan(box[0]):
            box = scale_boxes(box[None], rendered, size)[0]
    return {"light_x0": float(box[0]), "light_y0": float(box[1]), "light_x1": float(box[2]),
            "light_y1": float(box[3]), "light_lamps_seen": seen}


def resized_boxes(boxes, rendered: tuple[int, int], size: tuple[int, int]):
    """The ID pass's `ActorBoxes` of a frame rendered at `rendered`, in the pixels of the
    frame resampled to `size`."""
    import dataclasses

    from whydrive.sensors.degrade import scale_boxes

    area = size[0] * size[1] / (rendered[0] * rendered[1])
    return dataclasses.replace(boxes, box=scale_boxes(boxes.box, rendered, size),
                               box_px=np.rint(boxes.box_px * area).astype(boxes.box_px.dtype),
                               visible_px=np.rint(boxes.visible_px * area).astype(
                                   boxes.visible_px.dtype))


def actor_rows(boxes, info: dict, colours) -> list[dict]:
    """The actors a frame shows (their box in the frame), for the episode's actors table;
    `colours`: each actor's colour index (`Actors.colour`)."""
    a = info["actors"]
    rows = []
    for i in np.flatnonzero(boxes.in_view & np.asarray(a["active"])).tolist():
        x0, y0, x1, y1 = (float(v) for v in boxes.box[i])
        rows.append({"actor": int(a["id"][i]), "kind": a["kind"][i],
                     "colour": int(colours[i]),
                     "x0": x0, "y0": y0, "x1": x1, "y1": y1,
                     "box_px": int(boxes.box_px[i]), "visible_px": int(boxes.visible_px[i]),
                     "visible": float(boxes.visible[i]),
                     "distance_m": float(boxes.distance_m[i]), "x_m": float(a["x"][i]),
                     "y_m": float(a["y"][i]), "yaw_rad": float(a["yaw"][i]),
                     "speed_mps": float(a["speed"][i])})
    return rows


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


def _info(cfg: DriveConfig) -> dict:
    # The route count is left out: episode k depends only on the seed and k, so a drive
    # can be extended with more routes later.
    # Count overrides left at the preset's are left out too, so that drives recorded before
    # they existed resume (the writer compares the info exactly).
    config = {k: v for k, v in to_dict(cfg).items()
              if k != "routes" and not (k in WALKER_COUNTS and v is None)}
    info = {"town": cfg.town, "seed": cfg.seed, "driver": cfg.driver, "model": cfg.model,
            "fps": cfg.fps, "config": config,
            "env_config": to_dict(_env_config(cfg))}
    if cfg.traffic != "none":
        # Which definition the logged causes follow: a drive logged under another one
        # refuses to resume (the writer's info check) rather than mix the two.
        from whydrive.agent.causes import CAUSES_VERSION

        info["causes_version"] = CAUSES_VERSION
    if cfg.driver == "agent" and cfg.model:
        # The agent's shield is part of the driver; logged only where there is one, so that
        # drives recorded before shields existed resume as they were recorded.
        from whydrive.agent.shield import read_shield

        shield = read_shield(agent_path(cfg.model))
        if shield is not None:
            info["shield"] = to_dict(shield)
    return info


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
    writer = DriveLogWriter.create(out, _info(cfg))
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
