"""Writing drive logs: per episode a Parquet table and the camera frames, stored once: in
an H.264 MP4 by default, as JPEG files when asked for, or both.

Layout of a drive log directory (paths are the templates below):

    meta/info.json                      format version, town, seed, driver, config
    meta/episodes/episode_000007.json   written last, when an episode is complete
    data/episode_000007.parquet         one row per frame: time, pose, action, truth
    data/actors_000007.parquet          in traffic: one row per frame and actor in view
    videos/episode_000007.mp4           H.264 at the camera's frame rate
    frames/episode_000007/000123.jpg    only with JPEG frames

A row's `image` names its frame: the JPEG's path, else `videos/episode_000007.mp4#000123`
(`whydrive.drivelog.frames` reads both). The video takes a tenth of the bytes of JPEG
frames at quality 90 at 30 frames/s and a fifth at 10 (`benchmarks/drive_storage.py`), and
LeRobot's datasets store their camera streams the same way.

An episode exists for readers only once its `meta/episodes/*.json` is in place (written
to a temporary name, then renamed), so a killed drive leaves every finished episode
readable, and the next run with the same arguments redoes only the unfinished ones.
The narrow API follows LeRobot's dataset writer: create, add_frame, save_episode, finalize.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

DRIVELOG_FORMAT = "whydrive.drivelog"
DRIVELOG_VERSION = 3
"""3: frames in traffic carry the ego's light's head in the frame (`light_x0` .. `light_y1`,
`light_lamps_seen`; `rows.light_row`). 2: frames may live only in the episode's video
(`image` is then a video reference). Version 1 and 2 logs read as before (a version 2
drive in traffic has no light boxes: `whydrive.dataset.scene` then asks about its lights
as it always did)."""
READABLE_VERSIONS = (1, 2, 3)
FRAME_STORES = ("video", "jpeg", "both")
INFO_PATH = "meta/info.json"
EPISODE_META_PATH = "meta/episodes/episode_{episode:06d}.json"
EPISODE_DATA_PATH = "data/episode_{episode:06d}.parquet"
EPISODE_ACTORS_PATH = "data/actors_{episode:06d}.parquet"
"""Drives in traffic: one row per (frame, actor in the camera's view)."""
EPISODE_VIDEO_PATH = "videos/episode_{episode:06d}.mp4"
EPISODE_FRAMES_DIR = "frames/episode_{episode:06d}"
FRAME_NAME = "{frame:06d}.jpg"


ACTORS_SCHEMA = pa.schema([
    ("episode", pa.int32()), ("frame", pa.int32()), ("actor", pa.int32()),
    ("kind", pa.string()), ("colour", pa.int32()),
    ("x0", pa.float32()), ("y0", pa.float32()), ("x1", pa.float32()), ("y1", pa.float32()),
    ("box_px", pa.int32()), ("visible_px", pa.int32()), ("visible", pa.float32()),
    ("distance_m", pa.float32()), ("x_m", pa.float32()), ("y_m", pa.float32()),
    ("yaw_rad", pa.float32()), ("speed_mps", pa.float32()),
])
"""The actors table: `actor` is the row in `Actors`; the box is in frame pixels (x right, y
down) as `ActorBoxes` gives it; x_m, y_m, yaw_rad are in the car's frame (x forward, y
left)."""


def write_json_atomic(path: Path, data: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        json.dump(data, f, indent=1, sort_keys=True)
    os.replace(tmp, path)


def _as_version_1(info: dict) -> dict:
    """`info` as a version 1 drive wrote it: no `frames` in the config, only `video`."""
    config = dict(info.get("config") or {})
    frames = config.pop("frames", None)
    if frames == "video":  # video only did not exist in version 1: keep it a mismatch
        return info
    if frames is not None:
        config["video"] = frames == "both"
    return {**info, "version": 1, "config": config}


class DriveLogWriter:
    """Writes one drive log; several writers (one per worker process) may share a directory
    as long as they write different episodes."""

    def __init__(self, root: Path, info: dict, jpeg_quality: int = 90,
                 frames: str = "video") -> None:
        if frames not in FRAME_STORES:
            raise ValueError(f"frames is {frames!r}, expected video, jpeg or both")
        self.root = Path(root)
        self.info = info
        self.jpeg_quality = jpeg_quality
        self.video = frames in ("video", "both")
        self.jpeg = frames in ("jpeg", "both")
        self._episode: int | None = None
        self._rows: list[dict] = []
        self._actor_rows: list[dict] | None = None
        self._video_writer = None

    @classmethod
    def create(cls, root: str | Path, info: dict, **kwargs) -> DriveLogWriter:
        """Open `root` for writing. An existing log must have been made with the same info
        (so that resuming cannot mix two different drives)."""
        root = Path(root)
        info = {"format": DRIVELOG_FORMAT, "version": DRIVELOG_VERSION, **info}
        path = root / INFO_PATH
        if path.exists():
            old = json.loads(path.read_text())
            if old.get("version") == 1:
                # A version 1 drive resumes under the config that means what it did: JPEG
                # frames always, and the video unless --no-video.
                info = _as_version_1(info)
            if old != json.loads(json.dumps(info)):
                diff = sorted(k for k in set(old) | set(info) if old.get(k) != info.get(k))
                raise ValueError(f"{path}: this directory holds a different drive (field "
                                 f"{diff[0]!r} differs); choose another --out")
        else:
            write_json_atomic(path, info)
        return cls(root, info, **kwargs)

    def done_episodes(self) -> set[int]:
        d = self.root / "meta" / "episodes"
        return {int(p.stem.split("_")[1]) for p in d.glob("episode_*.json")} if d.exists() \
            else set()

    def start_episode(self, episode: int) -> None:
        """Begin an episode, clearing what an interrupted earlier attempt left of it."""
        self._episode = episode
        self._rows = []
        self._actor_rows = None
        frames_dir = self.root / EPISODE_FRAMES_DIR.format(episode=episode)
        if frames_dir.exists():
            shutil.rmtree(frames_dir)
        if self.jpeg:
            frames_dir.mkdir(parents=True)
        for tmpl in (EPISODE_DATA_PATH, EPISODE_VIDEO_PATH, EPISODE_ACTORS_PATH):
            (self.root / tmpl.format(episode=episode)).unlink(missing_ok=True)
        if self.video:
            vpath = self.root / EPISODE_VIDEO_PATH.format(episode=episode)
            vpath.parent.mkdir(parents=True, exist_ok=True)
            self._video_path = vpath
            self._video_writer = None  # opened at the first frame, when its size is known

    def add_frame(self, frame: np.ndarray, row: dict, actors: list[dict] | None = None
                  ) -> None:
        """Append one camera frame (H, W, 3 uint8) and its table row; in traffic, the
        actors it shows (rows of the episode's actors table, given for every frame, empty
        or not, once given for one)."""
        if self._episode is None:
            raise RuntimeError("add_frame before start_episode")
        k = len(self._rows)
        if self.jpeg:
            name = FRAME_NAME.format(frame=k)
            rel = f"{EPISODE_FRAMES_DIR.format(episode=self._episode)}/{name}"
            Image.fromarray(frame).save(self.root / rel, quality=self.jpeg_quality)
        else:
            from whydrive.drivelog.frames import video_ref

            rel = video_ref(EPISODE_VIDEO_PATH.format(episode=self._episode), k)
        if self.video:
            if self._video_writer is None:
                import imageio_ffmpeg

                h, w = frame.shape[:2]
                if h % 2 or w % 2:
                    raise ValueError(f"frame is {w}x{h}; H.264 video needs an even width "
                                     f"and height (or JPEG frames only)")
                # macro_block_size 2: ffmpeg would otherwise rescale a size that is not a
                # multiple of its block (1038x780 to 1040x784), and frames read back from
                # the video must be the frames recorded.
                self._video_writer = imageio_ffmpeg.write_frames(
                    str(self._video_path), (w, h), fps=self.info.get("fps", 30),
                    codec="libx264", pix_fmt_in="rgb24", quality=6, macro_block_size=2,
                    ffmpeg_log_level="error",
                    # x264's bytes depend on its thread count, which it takes from the
                    # CPUs it sees: pinned, a drive is the same bytes on every machine,
                    # under Ray or not.
                    output_params=["-preset", "veryfast", "-threads", "2"])
                self._video_writer.send(None)
            self._video_writer.send(np.ascontiguousarray(frame))
        self._rows.append({"episode": self._episode, "frame": k, "image": rel, **row})
        if actors is not None:
            if self._actor_rows is None:
                self._actor_rows = []
            self._actor_rows.extend({"episode": self._episode, "frame": k, **a}
                                    for a in actors)

    def save_episode(self, summary: dict) -> dict:
        """Close the episode: table, video, then the episode record that makes it visible."""
        ep = self._episode
        if ep is None:
            raise RuntimeError("save_episode before start_episode")
        if self._video_writer is not None:
            self._video_writer.close()
            self._video_writer = None
        table = pa.Table.from_pylist(self._rows)
        data_path = self.root / EPISODE_DATA_PATH.format(episode=ep)
        data_path.parent.mkdir(parents=True, exist_ok=True)
        tmp = data_path.with_suffix(".parquet.tmp")
        pq.write_table(table, tmp)
        os.replace(tmp, data_path)
        actors_rel = None
        if self._actor_rows is not None:
            actors_rel = EPISODE_ACTORS_PATH.format(episode=ep)
            path = self.root / actors_rel
            tmp = path.with_suffix(".parquet.tmp")
            pq.write_table(pa.Table.from_pylist(self._actor_rows, schema=ACTORS_SCHEMA), tmp)
            os.replace(tmp, path)
        record = {"episode": ep, "frames": len(self._rows),
                  "data": EPISODE_DATA_PATH.format(episode=ep), "actors": actors_rel,
                  "video": EPISODE_VIDEO_PATH.format(episode=ep) if self.video else None,
                  "frames_dir": EPISODE_FRAMES_DIR.format(episode=ep) if self.jpeg else None,
                  **summary}
        write_json_atomic(self.root / EPISODE_META_PATH.format(episode=ep), record)
        self._episode = None
        self._rows = []
        return record

    def finalize(self) -> None:
        if self._video_writer is not None:
            self._video_writer.close()
            self._video_writer = None
