"""Prints JSON: how often a drive's logged causes agree with the traffic's obvious reading.

Records town02 drives in `busy` traffic (unless --drives names recorded ones), samples
1,000 frames whose longitudinal action asks for a cause, and reads each one's situation
from the ground truth alone, as a person looking at the scene would:
  red_light   stopped or stopping with the ego's light red or yellow and its stop line
              within 30 m ahead, no car ahead before the line;
  pedestrian  a pedestrian in the path (standing) or walking into it within 15 m ahead;
  lead_car    a car ahead in the path within 2 s at the ego's speed (or 8 m when slow);
where more than one holds, the nearest. Frames none of these hold for are counted apart
(`no_obvious_reading`). The share of the rest whose logged cause is that reading is the
agreement, per reading and overall.

    python benchmarks/cause_agreement.py --driver agent --model models/agent-traffic
    python benchmarks/cause_agreement.py --drives runs/causes-town02
"""

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from whydrive.drivelog.reader import DriveLog


def obvious_reading(r) -> tuple[str, float]:
    """(reading, distance m) of one frame's row, or ("", inf)."""
    cands = []
    lead_ok = r.lead_gap_m >= 0
    if (r.longitudinal_action in ("stopped", "stopping") and r.light_state in ("r", "y")
            and 0 <= r.stop_line_m <= 30 and not (lead_ok and r.lead_gap_m < r.stop_line_m)):
        cands.append(("red_light", r.stop_line_m))
    for d in (r.pedestrian_m, r.walker_m):
        if 0 <= d <= 15:
            cands.append(("pedestrian", d))
    if lead_ok and r.lead_gap_m <= max(2.0 * r.speed_mps, 8.0):
        cands.append(("lead_car", r.lead_gap_m))
    return min(cands, key=lambda c: c[1]) if cands else ("", float("inf"))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--drives", type=Path, nargs="*")
    ap.add_argument("--driver", default="expert")
    ap.add_argument("--model", default=None)
    ap.add_argument("--routes", type=int, default=20)
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--out", type=Path, default=Path("runs/causes-town02"))
    ap.add_argument("--seed", type=int, default=7)
    args = ap.parse_args()
    drives = args.drives
    if not drives:
        # This interpreter's whydrive, whether or not its venv is on PATH.
        cmd = [sys.executable, "-m", "whydrive.cli", "drive", "--town", "town02", "--traffic",
               "busy", "--driver", args.driver, "--routes", str(args.routes), "--seed",
               str(args.seed), "--fps", "10", "--no-video", "--out", str(args.out)]
        if args.model:
            cmd += ["--model", args.model]
        subprocess.run(cmd, check=True, stdout=sys.stderr)
        drives = [args.out]
    frames = []
    for d in drives:
        f = DriveLog(d).frames()
        frames.append(f[f.cause_asked])
    import pandas as pd

    f = pd.concat(frames, ignore_index=True)
    rng = np.random.default_rng(0)
    sample = f.iloc[np.sort(rng.choice(len(f), size=min(args.frames, len(f)), replace=False))]
    readings = [obvious_reading(r)[0] for r in sample.itertuples()]
    sample = sample.assign(reading=readings)
    judged = sample[sample.reading != ""]
    per = {}
    for reading, g in judged.groupby("reading"):
        per[reading] = {"frames": len(g), "agreement": round(float((g.cause == reading).mean()),
                                                              4),
                        "logged_as": g.cause.value_counts().to_dict()}
    out = {"drives": [str(d) for d in drives], "frames_sampled": len(sample),
           "no_obvious_reading": int((sample.reading == "").sum()),
           "no_obvious_reading_logged_as": sample[sample.reading == ""].cause
           .value_counts().to_dict(),
           "judged": len(judged),
           "agreement": round(float((judged.cause == judged.reading).mean()), 4),
           "per_reading": per}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
