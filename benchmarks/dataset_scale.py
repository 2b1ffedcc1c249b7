"""Prints {"frames", "wall_s", "frames_per_s", ...}: labelled 640x480 frames per second
through the whole chain (drive, render, encode the frames in the default store, label,
write), then a balanced neutral-protocol dataset built from them.

    python benchmarks/dataset_scale.py [--frames 50000] [--workers 2] [--out runs/scale]
"""

import argparse
import json
import shutil
import time
from pathlib import Path

from whydrive.dataset.build import BuildConfig, build_dataset
from whydrive.drivelog.reader import DriveLog
from whydrive.drivelog.record import DriveConfig, record_drives

AGENT = Path(__file__).resolve().parents[1] / "models" / "agent-town01"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=50_000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default="runs/scale")
    ap.add_argument("--town", default="town01")
    a = ap.parse_args()
    out = Path(a.out)
    if out.exists():
        shutil.rmtree(out)
    driver = "agent" if (AGENT / "agent.json").exists() else "expert"
    t0 = time.perf_counter()
    routes, frames = 0, 0
    while frames < a.frames:
        # Add routes until the target is reached (the recorder resumes, never redoes).
        routes += max(a.workers, round((a.frames - frames) / 1200) if routes else 24)
        cfg = DriveConfig(town=a.town, driver=driver, model=str(AGENT) if driver == "agent"
                          else None, routes=routes, seed=11)
        frames = record_drives(cfg, out / "drive", workers=a.workers, progress=False)["frames"]
    t_drive = time.perf_counter() - t0
    log = DriveLog(out / "drive")
    df = log.frames()
    per_cat = df["maneuver"].value_counts()
    # The test split (a fifth of the size) comes from the fifth of episodes held out, and
    # only frames inside safe segments qualify (about half of a junction turn's frames):
    # a fifth of the rarest category's frames per category leaves room for both splits.
    size = int(per_cat.min() * 0.2) * 5
    t1 = time.perf_counter()
    build_dataset([out / "drive"], out / "dataset",
                  BuildConfig(protocol="neutral", size=str(size), test_towns=(),
                              paraphrase=False))
    t_build = time.perf_counter() - t1
    wall = time.perf_counter() - t0
    print(json.dumps({"frames": int(frames), "wall_s": round(wall, 1),
                      "frames_per_s": round(frames / wall, 1), "drive_wall_s": round(t_drive, 1),
                      "dataset_frames": size, "dataset_build_s": round(t_build, 1),
                      "episodes": len(log.episodes), "driver": driver, "workers": a.workers,
                      "width": 640, "height": 480,
                      "frames_per_category": {k: int(v) for k, v in per_cat.items()}}))


if __name__ == "__main__":
    main()
