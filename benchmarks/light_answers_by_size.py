"""Prints JSON: how the scene explainer's answers about a traffic light depend on how big the
light's head is in the frame, read from a `whydrive vqa evaluate` report on a scene dataset
(its predictions.csv, whose `box` is the head's box in the 640x480 frame).

- status ("What colour is the traffic light ahead?"): accuracy and the answers given, per
  colour, by the head's height in px;
- cause, where the cause is a red light: the share answered "red light", and the share
  answered "nothing", by the same bins.

Where accuracy climbs with the head's height and the small heads' misses are other colours
or "nothing", what holds the answers back is seeing the lamp, not reading the question.

    python benchmarks/light_answers_by_size.py R [R2 ...]   (R: the evaluate report's --out)
"""

import argparse
import itertools
import json
import re
from collections import Counter
from pathlib import Path

import pandas as pd

HEAD_PX = (0, 10, 15, 20, 30, 60, 1000)
"""Bins of the head's height in the frame, px (a head at its stop line is 15-20 px)."""


def _height(box: str) -> float:
    _, y0, _, y1 = (float(v) for v in box.split(","))
    return y1 - y0


def _colour(answer: str) -> str:
    """A status answer's colour ("The light is red." -> "red"), "none" without a light."""
    m = re.fullmatch(r"The light is (\w+)\.", answer)
    return m.group(1) if m else "none"


def light_answers(pred: pd.DataFrame) -> dict:
    pred = pred[pred["box"].notna()].copy()
    pred["head_px"] = pred["box"].map(_height)
    out: dict = {}
    status = pred[pred["family"] == "status"]
    red = pred[(pred["family"] == "cause") & (pred["cause"] == "red_light")]
    for name, df in (("status", status), ("cause_red_light", red)):
        rows = []
        for lo, hi in itertools.pairwise(HEAD_PX):
            g = df[(df["head_px"] > lo) & (df["head_px"] <= hi)]
            if not len(g):
                continue
            row = {"from_px": lo, "to_px": hi, "questions": len(g),
                   "accuracy": round(float(g["correct"].mean()), 3)}
            if name == "status":
                row["per_colour"] = {
                    _colour(a): {"questions": len(h),
                                "accuracy": round(float(h["correct"].mean()), 3),
                                "answered": dict(Counter(h["predicted"].map(_colour)))}
                    for a, h in g.groupby("answer")}
            else:
                row["answered_nothing"] = round(float((g["predicted_cause"] == "none").mean()),
                                                3)
            rows.append(row)
        median = round(float(df["head_px"].median()), 1) if len(df) else None
        out[name] = {"questions": len(df), "head_px_median": median, "by_head_px": rows}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("reports", type=Path, nargs="+")
    a = ap.parse_args()
    res = {}
    for r in a.reports:
        f = r / "predictions.csv"
        if not f.is_file():
            raise SystemExit(f"{f}: not found; expected the predictions a `whydrive vqa "
                             f"evaluate` report on a scene dataset writes")
        res[str(r)] = light_answers(pd.read_csv(f))
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
