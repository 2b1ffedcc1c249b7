"""Reading drive logs written by `DriveLogWriter`."""

from __future__ import annotations

import json
from functools import cached_property
from pathlib import Path

import pandas as pd

from whydrive.drivelog.writer import DRIVELOG_FORMAT, DRIVELOG_VERSION, INFO_PATH


class DriveLog:
    """A drive log directory: its info, its finished episodes and their per-frame tables."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        path = self.root / INFO_PATH
        if not path.exists():
            raise ValueError(f"{self.root}: not a drive log (no {INFO_PATH})")
        info = json.loads(path.read_text())
        if info.get("format") != DRIVELOG_FORMAT:
            raise ValueError(f"{path}: field 'format' is {info.get('format')!r}, expected "
                             f"{DRIVELOG_FORMAT!r}")
        if info.get("version") != DRIVELOG_VERSION:
            raise ValueError(f"{path}: unknown version {info.get('version')!r}, this whydrive "
                             f"reads version {DRIVELOG_VERSION}")
        self.info = info

    @property
    def town(self) -> str:
        return self.info["town"]

    @property
    def fps(self) -> float:
        """Camera frames per second of the drive."""
        return float(self.info["config"]["fps"])

    @cached_property
    def episodes(self) -> list[dict]:
        """Finished episodes, in episode order."""
        d = self.root / "meta" / "episodes"
        recs = [json.loads(p.read_text()) for p in sorted(d.glob("episode_*.json"))]
        return sorted(recs, key=lambda r: r["episode"])

    def table(self, episode: int) -> pd.DataFrame:
        rec = next((r for r in self.episodes if r["episode"] == episode), None)
        if rec is None:
            raise KeyError(f"{self.root}: no finished episode {episode}")
        return pd.read_parquet(self.root / rec["data"])

    def frames(self) -> pd.DataFrame:
        """All frames of all finished episodes, with the town and the episode outcome."""
        parts = []
        for rec in self.episodes:
            t = pd.read_parquet(self.root / rec["data"])
            t["outcome"] = rec["outcome"]
            parts.append(t)
        df = pd.concat(parts, ignore_index=True) if parts else pd.DataFrame()
        df["town"] = self.town
        return df

    def image_path(self, rel: str) -> Path:
        return self.root / rel
