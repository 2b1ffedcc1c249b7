"""How often the frame shows the ego's light where the scene questions talk about it.

For drives recorded in traffic with light boxes (drive log version 3), prints JSON with,
per drive and in all: the frames the old rule asked the light's colour of (a light 5-50 m
before its stop line), how many of them show its head whole (`dataset.scene.light_view`),
the frames the new rule asks it of (0-50 m, head seen), and the red-light cause frames
(the car stopped, stopping, slowing or starting for a red light) that show the light.

    python benchmarks/light_in_view.py --drives runs/scene-drive-town01 \
        runs/scene-agent-town01 runs/causes-town02-expert
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from whydrive.dataset.scene import LIGHT_AHEAD_M, head_seen
from whydrive.drivelog.reader import DriveLog


def counts(f) -> dict:
    lit = f.light_state.isin(["r", "y", "G"])
    seen = head_seen(f.light_lamps_seen, f.light_y0, f.light_y1)
    old = lit & f.stop_line_m.between(*LIGHT_AHEAD_M)
    new = lit & f.stop_line_m.between(0.0, LIGHT_AHEAD_M[1]) & seen
    red = f.cause_asked.astype(bool) & f.cause.eq("red_light")
    return {"frames": int(len(f)), "old_rule_light_frames": int(old.sum()),
            "old_rule_head_seen": int((old & seen).sum()),
            "old_rule_head_seen_share": round(float((old & seen).sum() / max(old.sum(), 1)), 4),
            "new_rule_light_frames": int(new.sum()),
            "red_light_cause_frames": int(red.sum()),
            "red_light_cause_head_seen": int((red & seen).sum()),
            "red_light_cause_head_seen_share": round(float((red & seen).sum()
                                                           / max(red.sum(), 1)), 4)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--drives", type=Path, nargs="+", required=True)
    args = ap.parse_args()
    import pandas as pd

    per, frames = {}, []
    for d in args.drives:
        f = DriveLog(d).frames()
        if "light_lamps_seen" not in f.columns:
            raise SystemExit(f"{d}: recorded without light boxes (drive log version 3 "
                             f"records them); record it again with `whydrive drive --traffic`")
        per[str(d)] = counts(f)
        frames.append(f)
    print(json.dumps({"all": counts(pd.concat(frames, ignore_index=True)), "drives": per}))


if __name__ == "__main__":
    main()
