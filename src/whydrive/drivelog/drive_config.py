"""What a drive is: `DriveConfig`, its checks, its driver, env and camera, and the info
its log records (`drive_info`). `drivelog.record` drives it.

Episode k of a drive uses env seed `seed * 1_000_003 + k` (its route) and, with
appearance "random", `Appearance.random(seed * 1_000_003 + k)` ("wide": `Appearance.wide`
of the same seed), so any episode can be re-driven alone, resumed, or given to any worker
with the same result.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from whydrive.config import EnvConfig, to_dict
from whydrive.drivelog.writer import FRAME_STORES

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


def default_agent(traffic: str | None = "none") -> str:
    """The agent a command drives with when none is named: the committed static agent
    without traffic, the traffic agent in traffic (the static one is blind to it)."""
    return DEFAULT_AGENT if traffic in (None, "none") else DEFAULT_TRAFFIC_AGENT


def agent_path(model: str) -> Path:
    """Where the agent of `model` (as recorded) is loaded from: the default string falls back
    to the committed agent when the working directory has no such folder."""
    if model in (DEFAULT_AGENT, DEFAULT_TRAFFIC_AGENT) and not Path(model).exists():
        from whydrive.paths import AGENT_DIR, TRAFFIC_AGENT_DIR

        return AGENT_DIR if model == DEFAULT_AGENT else TRAFFIC_AGENT_DIR
    return Path(model)


def env_config_of(cfg: DriveConfig) -> EnvConfig:
    """The env a drive of `cfg` runs in."""
    from whydrive.world.traffic.config import traffic_of

    return EnvConfig(route_min_m=cfg.route_min_m, route_max_m=cfg.route_max_m,
                     traffic=traffic_of(cfg.traffic, cfg.far_signals, **cfg.walker_counts()))


def make_policy(cfg: DriveConfig):
    """The driver's factory: called with the env's config, it gives (policy, reset)."""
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
        make_policy(cfg)(env_config_of(cfg))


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


def drive_info(cfg: DriveConfig) -> dict:
    """The drive log's info for `cfg` (`meta/info.json`), compared exactly on resuming."""
    # The route count is left out: episode k depends only on the seed and k, so a drive
    # can be extended with more routes later.
    # Count overrides left at the preset's are left out too, so that drives recorded before
    # they existed resume (the writer compares the info exactly).
    config = {k: v for k, v in to_dict(cfg).items()
              if k != "routes" and not (k in WALKER_COUNTS and v is None)}
    info = {"town": cfg.town, "seed": cfg.seed, "driver": cfg.driver, "model": cfg.model,
            "fps": cfg.fps, "config": config,
            "env_config": to_dict(env_config_of(cfg))}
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
