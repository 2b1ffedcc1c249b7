"""Reading drive logs written by `DriveLogWriter`.

Anything that is not a readable drive log (no directory, no or broken `meta/info.json`, a
broken episode record or table) raises ValueError with one sentence naming the file.
"""

from __future__ import annotations

import json
from functools import cached_property
from pathlib import Path
from typing import Any

import pandas as pd

from whydrive.drivelog.writer import DRIVELOG_FORMAT, INFO_PATH, READABLE_VERSIONS

EXPECTED = "expected a drive log directory written by `whydrive drive`"


def read_json(path: Path, what: str) -> Any:
    """A JSON file's content; unreadable, non-UTF-8 or invalid JSON raises ValueError naming
    the file and `what` was expected there."""
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        reason = "not UTF-8 text" if isinstance(e, UnicodeDecodeError) else f"not valid JSON ({e})"
        raise ValueError(f"{path}: {reason}; expected {what}") from None
    except OSError as e:
        raise ValueError(f"{path}: cannot be read ({e.strerror}); expected {what}") from None


class DriveLog:
    """A drive log directory: its info, its finished episodes and their per-frame tables."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        if not self.root.exists():
            raise ValueError(f"{self.root}: no such directory; {EXPECTED}")
        if not self.root.is_dir():
            raise ValueError(f"{self.root}: is a file, not a drive log; {EXPECTED}")
        path = self.root / INFO_PATH
        if not path.is_file():
            raise ValueError(f"{self.root}: not a drive log (no {INFO_PATH}); {EXPECTED}")
        info = read_json(path, "a drive log's info")
        if not isinstance(info, dict):
            raise ValueError(f"{path}: holds a JSON {type(info).__name__}, expected an object "
                             f"(a drive log's info)")
        if info.get("format") != DRIVELOG_FORMAT:
            raise ValueError(f"{path}: field 'format' is {info.get('format')!r}, expected "
                             f"{DRIVELOG_FORMAT!r}")
        if info.get("version") not in READABLE_VERSIONS:
            raise ValueError(f"{path}: unknown version {info.get('version')!r}, this whydrive "
                             f"reads versions {', '.join(map(str, READABLE_VERSIONS))}")
        if not isinstance(info.get("town"), str):
            raise ValueError(f"{path}: field 'town' is {info.get('town')!r}, expected a town "
                             f"name")
        self.info = info
        self.fps  # noqa: B018  (refuses a missing or bad frame rate now, not mid-build)

    @property
    def town(self) -> str:
        return self.info["town"]

    @property
    def fps(self) -> float:
        """Camera frames per second of the drive."""
        fps = (self.info.get("config") or {}).get("fps", self.info.get("fps"))
        if not isinstance(fps, int | float) or isinstance(fps, bool) or fps <= 0:
            raise ValueError(f"{self.root / INFO_PATH}: field 'config.fps' is {fps!r}, expected "
                             f"a positive frame rate")
        return float(fps)

    @cached_property
    def episodes(self) -> list[dict]:
        """Finished episodes, in episode order."""
        d = self.root / "meta" / "episodes"
        recs = []
        for p in sorted(d.glob("episode_*.json")):
            rec = read_json(p, "an episode record of a drive log")
            if not (isinstance(rec, dict) and isinstance(rec.get("episode"), int)
                    and isinstance(rec.get("data"), str)):
                raise ValueError(f"{p}: not an episode record (needs an integer 'episode' and "
                                 f"a 'data' path); {EXPECTED}")
            recs.append(rec)
        return sorted(recs, key=lambda r: r["episode"])

    def _read_table(self, rec: dict) -> pd.DataFrame:
        path = self.root / rec["data"]
        if not path.is_file():
            raise ValueError(f"{path}: missing, though episode {rec['episode']} is recorded as "
                             f"finished; the drive log is incomplete")
        try:
            return pd.read_parquet(path)
        except Exception as e:  # pyarrow raises ArrowInvalid, OSError, ... for a broken file
            reason = (str(e).splitlines() or [type(e).__name__])[0].strip().split(". ")[0][:120]
            raise ValueError(f"{path}: not a readable Parquet table ({reason}); the drive log "
                             f"is damaged") from None

    def table(self, episode: int) -> pd.DataFrame:
        rec = next((r for r in self.episodes if r["episode"] == episode), None)
        if rec is None:
            raise KeyError(f"{self.root}: no finished episode {episode}")
        return self._read_table(rec)

    def actors(self, episode: int) -> pd.DataFrame:
        """The actors each frame of an episode shows (drives in traffic; `ACTORS_SCHEMA`),
        empty for a drive without traffic."""
        from whydrive.drivelog.writer import ACTORS_SCHEMA

        rec = next((r for r in self.episodes if r["episode"] == episode), None)
        if rec is None:
            raise KeyError(f"{self.root}: no finished episode {episode}")
        if not rec.get("actors"):
            return ACTORS_SCHEMA.empty_table().to_pandas()
        return self._read_table({**rec, "data": rec["actors"]})

    def frames(self) -> pd.DataFrame:
        """All frames of all finished episodes, with the town and the episode outcome."""
        parts = []
        for rec in self.episodes:
            t = self._read_table(rec)
            t["outcome"] = rec.get("outcome")
            parts.append(t)
        df = pd.concat(parts, ignore_index=True) if parts else pd.DataFrame()
        df["town"] = self.town
        return df

    def frame_ref(self, rel: str) -> str:
        """A row's `image` as a reference `whydrive.drivelog.frames.FrameReader` reads: a
        JPEG's path, or a frame of the episode's video."""
        return str(self.root / rel)
