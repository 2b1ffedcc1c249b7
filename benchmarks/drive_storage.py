"""Bytes a drive takes per 1,000 frames, stored the old way (JPEG frames beside the H.264
video: drive log version 1's default, `--frames both`) and the new default (the video
alone, `--frames video`), and whether the answers' accuracy on datasets built from the two
is the same (issue 20).

The same drives (same seeds and config) are recorded in both stores, so their tables are
the same rows but for the `image` column (checked). The drives are those the committed
explainer's own data was made from, with other seeds: town01 at 30 frames/s (the drive
default) and town02 at 10 frames/s, so bytes are given at both rates. Accuracy: a neutral
dataset is built from each store's pair of drives (town01 for training, town02 and held-out
town01 episodes for testing), and the committed explainer (models/vqa-town01) answers each
test split; the JPEG one links the drives' JPEGs, the video one decodes its frames from
the videos.

    python benchmarks/drive_storage.py [--size 1000] [--out runs/storage]

Every step is skipped when its result is already in --out (resumable). About 30 minutes
here from nothing.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import pandas as pd

REPO = Path(__file__).resolve().parents[1]
WHYDRIVE = str(Path(sys.executable).parent / "whydrive")


def run(*args: str, capture: bool = False) -> str:
    print("$ whydrive " + " ".join(args), file=sys.stderr, flush=True)
    res = subprocess.run([WHYDRIVE, *args], cwd=REPO, check=True, text=True,
                         stdout=subprocess.PIPE if capture else None)
    return res.stdout if capture else ""


DRIVES = {"town01": ["--routes", "40", "--seed", "402", "--fps", "30"],
          "town02": ["--routes", "20", "--seed", "403", "--fps", "10", "--route-max-m", "1200"]}
"""As benchmarks/vqa_seeds.py's drives (the agent), other seeds."""


def drive(out: Path, store: str, town: str) -> Path:
    flags = DRIVES[town]
    routes = int(flags[flags.index("--routes") + 1])
    if not (out / "meta" / "episodes").is_dir() or len(
            list((out / "meta" / "episodes").glob("*.json"))) < routes:
        run("drive", "--town", town, *flags, "--frames", store, "--workers", "2",
            "--out", str(out))
    return out


def sizes(root: Path) -> dict:
    from whydrive.drivelog import DriveLog

    frames = sum(r["frames"] for r in DriveLog(root).episodes)

    def mb(sub: str) -> float:
        return sum(p.stat().st_size for p in (root / sub).rglob("*") if p.is_file()) / 1e6 \
            if (root / sub).exists() else 0.0

    total = sum(p.stat().st_size for p in root.rglob("*") if p.is_file()) / 1e6
    return {"frames": frames, "total_mb": round(total, 2),
            "videos_mb": round(mb("videos"), 2), "jpeg_mb": round(mb("frames"), 2),
            "tables_mb": round(mb("data") + mb("meta"), 3),
            "mb_per_1000_frames": round(1000 * total / frames, 2)}


def same_rows(a: Path, b: Path) -> bool:
    from whydrive.drivelog import DriveLog

    fa, fb = DriveLog(a).frames(), DriveLog(b).frames()
    return fa.drop(columns="image").equals(fb.drop(columns="image"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=1000)
    ap.add_argument("--out", default="runs/storage")
    a = ap.parse_args()
    out = Path(a.out)
    result: dict = {"bytes": {}, "same_rows": {}}
    for town in DRIVES:
        fps = DRIVES[town][DRIVES[town].index("--fps") + 1]
        key = f"{town}_{fps}fps"
        pair = {s: drive(out / f"{key}-{s}", s, town) for s in ("both", "video")}
        both, video = sizes(pair["both"]), sizes(pair["video"])
        result["bytes"][key] = {"both (version 1 default)": both, "video (default)": video,
                                "ratio": round(video["mb_per_1000_frames"]
                                               / both["mb_per_1000_frames"], 3)}
        result["same_rows"][key] = same_rows(pair["both"], pair["video"])
    accuracy = {}
    for s in ("both", "video"):
        ds = out / f"ds-{s}"
        if not (ds / "card.json").exists():
            run("dataset", "build", "--drives", str(out / f"town01_30fps-{s}"), "--drives",
                str(out / f"town02_10fps-{s}"), "--protocol", "neutral", "--size",
                str(a.size), "--out", str(ds))
        report = out / f"eval-{s}"
        if not (report / "metrics.json").exists():
            run("vqa", "evaluate", "--model", "models/vqa-town01", "--data", str(ds),
                "--split", "test", "--no-baselines", "--out", str(report), "--json",
                capture=True)
        m = json.loads((report / "metrics.json").read_text())
        accuracy[s] = {k: m[k] for k in ("n", "accuracy", "ci95", "per_town") if k in m}
        accuracy[s]["dataset_mb"] = round(sum(p.stat().st_size for p in
                                              (ds / "images").rglob("*") if p.is_file())
                                          / 1e6, 1)
    t_both = pd.read_csv(out / "ds-both" / "test.csv")
    t_video = pd.read_csv(out / "ds-video" / "test.csv")
    result["datasets_same_questions"] = t_both.drop(columns=["Path", "PrevPath"]).equals(
        t_video.drop(columns=["Path", "PrevPath"]))
    result["accuracy"] = accuracy
    result["accuracy_difference"] = round(accuracy["video"]["accuracy"]
                                          - accuracy["both"]["accuracy"], 4)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
