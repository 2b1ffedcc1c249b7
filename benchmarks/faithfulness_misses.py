"""Prints JSON: where the scene explainer's cause answers fail to follow a removed cause,
read from a `whydrive vqa faithfulness --protocol scene` report and the drives it ran on.

- red lights: the share of answers that change when the light turns green, by the height of
  the light's head in the frame (`light_y1 - light_y0`, px) and by the distance to the stop
  line;
- lead cars whose hazard was wider than the car (`also_removed` > 0, a queue): how many,
  and the share of answers that change.

    python benchmarks/faithfulness_misses.py R   (R: the faithfulness report's --out)
"""

import argparse
import itertools
import json
from pathlib import Path

import pandas as pd

from whydrive.drivelog.reader import DriveLog

HEAD_PX = (0, 10, 20, 40, 1000)
STOP_M = (-1, 2, 5, 10, 20, 60)


def _binned(df: pd.DataFrame, col: str, edges) -> list[dict]:
    out = []
    for lo, hi in itertools.pairwise(edges):
        g = df[(df[col] > lo) & (df[col] <= hi)]
        if len(g):
            out.append({"from": lo, "to": hi, "frames": len(g),
                        "changed": round(float(g["changed"].mean()), 3)})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("report", type=Path)
    a = ap.parse_args()
    f = pd.read_csv(a.report / "frames.csv")
    f = f[f["changed"].notna()]
    f["changed"] = f["changed"].astype(bool)
    tables, rows = {}, []
    for r in f.itertuples():
        key = (r.drive, r.episode)
        if key not in tables:
            tables[key] = DriveLog(r.drive).table(r.episode).set_index("frame")
        t = tables[key].loc[r.frame]
        rows.append({"head_px": float(t["light_y1"] - t["light_y0"]),
                     "stop_line_m": float(t["stop_line_m"])})
    f = pd.concat([f.reset_index(drop=True), pd.DataFrame(rows)], axis=1)
    red = f[f["cause"] == "red_light"]
    queue = f[(f["cause"] == "lead_car") & (f["also_removed"] > 0)]
    print(json.dumps({
        "report": str(a.report),
        "red_light": {"frames": len(red), "changed": round(float(red["changed"].mean()), 3),
                      "by_head_px": _binned(red, "head_px", HEAD_PX),
                      "by_stop_line_m": _binned(red, "stop_line_m", STOP_M)},
        "lead_car_queues": {"frames": len(queue),
                            "changed": round(float(queue["changed"].mean()), 3)
                            if len(queue) else None}}, indent=1))


if __name__ == "__main__":
    main()
