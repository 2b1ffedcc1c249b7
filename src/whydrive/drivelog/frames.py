"""Reading a drive's camera frames, whether stored as JPEG files or only in the episode's
H.264 video (the default since drive log version 2: each frame stored once).

A frame is named by its reference, the drive table's `image` column joined to the drive's
root: a JPEG path, or `.../videos/episode_000007.mp4#000123`, frame 123 of that video.
`FrameReader` decodes a video forward with one ffmpeg process per video and keeps the last
frames it decoded, so reading frames in their order (as dataset building and the
faithfulness checks do, a frame and the one 0.3 s before it) decodes each video once, at
about 650 frames/s here; a jump backwards, or far ahead, restarts the decoder at that
frame (`-ss` before the input seeks to the key frame before it and decodes forward, which
gives the same pixels as decoding from the start).
"""

from __future__ import annotations

import os
import re
from collections import OrderedDict, deque
from pathlib import Path

import numpy as np

VIDEO_REF = re.compile(r"^(?P<video>.+\.mp4)#(?P<index>\d+)$")
REF_DIGITS = 6
AHEAD = 120
"""Frames a decoder may skip forward before a seek is cheaper than decoding on."""


def video_ref(video_rel: str, frame: int) -> str:
    """The `image` column's value for frame `frame` of an episode's video."""
    return f"{video_rel}#{frame:0{REF_DIGITS}d}"


def parse_ref(ref: str | os.PathLike) -> tuple[Path, int] | None:
    """(video path, frame index) for a video frame's reference, else None (an image file)."""
    m = VIDEO_REF.match(os.fspath(ref))
    return (Path(m["video"]), int(m["index"])) if m else None


def sort_key(ref: str | os.PathLike) -> tuple[str, int]:
    """An order that reads each video forward once."""
    v = parse_ref(ref)
    return (str(v[0]), v[1]) if v else (os.fspath(ref), -1)


class _Cursor:
    """One ffmpeg decoder on one video, at frame `next_index`, with the last frames kept."""

    def __init__(self, path: Path, start: int, keep: int) -> None:
        self.path = path
        # A seek needs the frame rate (half a frame early: the first frame at or after
        # that time is frame `start`); reading from the start does not.
        params = [] if start == 0 else ["-ss", f"{(start - 0.5) / _video_fps(path):.6f}"]
        self._gen, meta = _open(path, params)
        self.w, self.h = (int(x) for x in meta["size"])
        self.next_index = start
        self.kept: deque[tuple[int, np.ndarray]] = deque(maxlen=keep)

    def advance_to(self, index: int) -> np.ndarray:
        for k, f in reversed(self.kept):
            if k == index:
                return f
        while self.next_index <= index:
            try:
                raw = next(self._gen)
            except StopIteration:
                raise ValueError(f"{self.path}: ends before frame {index}; the drive log is "
                                 f"damaged") from None
            f = np.frombuffer(raw, np.uint8).reshape(self.h, self.w, 3)
            self.kept.append((self.next_index, f))
            self.next_index += 1
        return self.kept[-1][1]

    def can_reach(self, index: int) -> bool:
        return (any(k == index for k, _ in self.kept)
                or self.next_index <= index <= self.next_index + AHEAD)

    def close(self) -> None:
        self._gen.close()


def _open(path: Path, params: list[str]):
    """(frame generator, its metadata) of an ffmpeg decoder on `path`; a missing or
    unreadable video raises ValueError naming it."""
    import imageio_ffmpeg

    if not path.is_file():
        raise ValueError(f"{path}: no such video; the drive log is incomplete")
    gen = imageio_ffmpeg.read_frames(str(path), pix_fmt="rgb24", input_params=params)
    try:
        return gen, next(gen)
    except (RuntimeError, OSError, StopIteration) as e:
        gen.close()
        first = (str(e).strip().splitlines() or [type(e).__name__])[0][:120]
        raise ValueError(f"{path}: not a readable video ({first}); the drive log is "
                         f"damaged") from None


_FPS: dict[Path, float] = {}


def _video_fps(path: Path) -> float:
    if path not in _FPS:
        gen, meta = _open(path, [])
        gen.close()
        _FPS[path] = float(meta["fps"])
    return _FPS[path]


class FrameReader:
    """Frames by reference (see the module's docstring), as (H, W, 3) uint8 RGB arrays.
    Arrays it returns are read-only views that stay valid. Use as a context manager, or
    call `close()`, to end its decoders."""

    def __init__(self, keep: int = 32, videos: int = 4) -> None:
        self.keep, self.videos = keep, videos
        self._cursors: OrderedDict[Path, _Cursor] = OrderedDict()

    def read(self, ref: str | os.PathLike) -> np.ndarray:
        v = parse_ref(ref)
        if v is None:
            from whydrive.vqa.encoders import load_rgb

            return load_rgb(ref)
        path, index = v
        cur = self._cursors.get(path)
        if cur is None or not cur.can_reach(index):
            if cur is not None:
                cur.close()
            cur = self._cursors[path] = _Cursor(path, index, self.keep)
        self._cursors.move_to_end(path)
        while len(self._cursors) > self.videos:
            self._cursors.popitem(last=False)[1].close()
        return cur.advance_to(index)

    def read_many(self, refs: list) -> list[np.ndarray]:
        """Frames in the order given, decoded in the order that reads each video once."""
        order = sorted(range(len(refs)), key=lambda i: sort_key(refs[i]))
        out: list = [None] * len(refs)
        for i in order:
            out[i] = self.read(refs[i])
        return out

    def close(self) -> None:
        for c in self._cursors.values():
            c.close()
        self._cursors.clear()

    def __enter__(self) -> FrameReader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
