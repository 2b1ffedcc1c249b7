"""Faithfulness: do the answers follow what the agent really did? (PAPER.md s.6)

On the agent's own drives (not curated frames), every k-th frame is explained with a
neutral why-question and the maneuver the answer names is compared with the drive log:
- agreement, overall, per category, and at segment boundaries (first and last frames of
  each maneuver);
- the mirror test: the horizontally mirrored frame must swap left and right in the answer;
- controls: blank, noise and shuffled (another frame's) images, whose accuracy should fall
  to chance and whose confidence should drop;
- temporal consistency: how often the answer flips inside one maneuver segment;
- agreement by distance (along the route) to the nearest maneuver change: the logged
  maneuver is the lane under the car's centre, while the camera sees the road only from
  `nearest_ground_m` ahead, so a frame a few metres before a bend already shows only bend.
"""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import pandas as pd

from whydrive.dataset.build import PREV_OFFSET_S, prev_offset_frames
from whydrive.dataset.protocols import maneuver_of_answer
from whydrive.drivelog.reader import DriveLog
from whydrive.sensors.camera import nearest_ground_m
from whydrive.vqa.explainer import Explainer
from whydrive.world.maneuver import MANEUVERS, Maneuver

WHY = "Why is the car doing this?"
SCENE_ACTION = "What is the car doing?"
"""The scene protocol's action question: its answers name the maneuver too."""
CHANGE_BINS_M = (-np.inf, -10.0, -3.0, -1.0, 0.0, 3.0, 10.0, np.inf)
"""Edges of the distance-to-change bins (m; positive: the change is still ahead)."""
_BIN_SPANS = list(itertools.pairwise(None if np.isinf(e) else float(e) for e in CHANGE_BINS_M))
"""(from_m, to_m) of each bin as written to JSON, which has no infinity: null."""


def _named(ex: Explainer, probs: np.ndarray) -> tuple[list[str | None], np.ndarray]:
    top = probs.argmax(1)
    names = []
    for i in top:
        m = maneuver_of_answer(ex.answers[i])
        names.append(m.value if m else None)
    return names, probs.max(1)


def episode_tables(drives: list[str | Path], prev_offset_s: float):
    """(drive, log, frames back to the previous frame, episode record, its table sorted by
    frame) for every episode of `drives`."""
    for d in drives:
        log = DriveLog(d)
        back = prev_offset_frames(log.fps, prev_offset_s)
        for rec in log.episodes:
            yield d, log, back, rec, log.table(rec["episode"]).sort_values(
                "frame").reset_index(drop=True)


def sample_frames(drives: list[str | Path], every: int, prev_offset_s: float = PREV_OFFSET_S
                  ) -> pd.DataFrame:
    """Every k-th frame of every episode, with its logged maneuver, segment, whether it
    lies at a segment boundary (the first or last two frames of a maneuver) and `change_m`,
    the distance along the route to the nearest maneuver change (positive when it is still
    ahead; NaN in an episode of one maneuver). `prev` is the frame `prev_offset_s` earlier."""
    rows = []
    for d, log, back, rec, t in episode_tables(drives, prev_offset_s):
        seg = (t["maneuver"] != t["maneuver"].shift()).cumsum()
        first = seg != seg.shift()
        last = seg != seg.shift(-1)
        progress = t["progress_m"].to_numpy()
        changes = progress[np.nonzero(first.to_numpy()[1:])[0] + 1]
        for i in range(0, len(t), every):
            rows.append({"drive": str(d), "episode": rec["episode"],
                         "frame": int(t["frame"][i]),
                         "t_s": float(t["t_s"][i]), "maneuver": t["maneuver"][i],
                         "segment": f"{d}:{rec['episode']}:{int(seg[i])}",
                         "boundary": bool(first[i] or last[i] or
                                          (i >= 1 and first[i - 1]) or
                                          (i + 1 < len(t) and last[i + 1])),
                         "change_m": float(_nearest(changes - progress[i])),
                         "image": log.frame_ref(t["image"][i]),
                         "prev": log.frame_ref(t["image"][max(0, i - back)])})
    if not rows:
        raise ValueError(f"{', '.join(map(str, drives))}: no frames to explain")
    return pd.DataFrame(rows)


def _nearest(d: np.ndarray) -> float:
    return float(d[np.argmin(np.abs(d))]) if len(d) else float("nan")


def explain_frames(ex: Explainer, df: pd.DataFrame, batch: int = 16, seed: int = 0,
                   progress: bool = True, question: str = WHY) -> pd.DataFrame:
    """Adds the answered maneuver and its confidence for the frame, its mirror and the
    blank, noise and shuffled controls."""
    from tqdm import tqdm

    from whydrive.drivelog.frames import FrameReader

    rng = np.random.default_rng(seed)
    shuffled = rng.permutation(len(df))
    out: dict[str, list] = {k: [] for k in ("pred", "conf", "mirror_pred", "blank_pred",
                                            "blank_conf", "noise_pred", "noise_conf")}
    blank = None
    with FrameReader() as reader:
        for s in tqdm(range(0, len(df), batch), disable=not progress,
                      desc=f"faithfulness frames ({ex.config.kind})"):
            part = df.iloc[s:s + batch]
            q = [question] * len(part)
            # One read for both: in frame order, each video is decoded once.
            both = reader.read_many([*part["image"], *part["prev"]])
            frames, prevs = both[:len(part)], both[len(part):]
            if blank is None:
                blank = np.full_like(frames[0], 127)
            variants = {
                "": (frames, prevs),
                "mirror_": ([np.ascontiguousarray(f[:, ::-1]) for f in frames],
                            [np.ascontiguousarray(f[:, ::-1]) for f in prevs]),
                "blank_": ([blank] * len(frames), [blank] * len(frames)),
                "noise_": ([rng.integers(0, 256, f.shape, dtype=np.uint8)
                            for f in frames], None)}
            for key, (imgs, pimgs) in variants.items():
                names, conf = _named(ex, ex.probabilities(imgs, q, pimgs))
                out[key + "pred"] += names
                if key + "conf" in out:
                    out[key + "conf"] += list(conf)
    # The shuffled control asks the same question about another frame of the sample (its
    # image and previous frame): that frame's own answer, so it is read off, not re-asked.
    out["shuf_pred"] = [out["pred"][j] for j in shuffled]
    out["shuf_conf"] = [out["conf"][j] for j in shuffled]
    df = df.copy()
    for k, v in out.items():
        df[k] = v
    return df


def _balanced(pred: pd.Series, truth: pd.Series) -> float:
    """Mean over logged categories of the share answered right (chance: 1 / categories)."""
    return float(np.mean([(pred[truth == c] == c).mean() for c in sorted(set(truth))]))


def summarize(df: pd.DataFrame) -> dict:
    """The faithfulness measures of explained frames (see `explain_frames`).

    `chance` is the accuracy of always giving the most common logged maneuver: what an
    answer that ignores the image can reach. The `balanced_` measures average over
    categories, where chance is 1 / categories."""
    df = df.copy()
    df["agree"] = df["pred"] == df["maneuver"]
    df["mirror_expected"] = [Maneuver(m).mirrored().value if isinstance(m, str) else None
                            for m in df["pred"]]
    df["mirror_ok"] = df["mirror_pred"] == df["mirror_expected"]
    flips, pairs = 0, 0
    for _, g in df.groupby("segment", sort=False):
        p = list(g["pred"])
        pairs += max(0, len(p) - 1)
        flips += sum(a != b for a, b in itertools.pairwise(p))
    truth = df["maneuver"]
    cats = sorted(set(truth))
    by_change = []
    if "change_m" in df:
        bins = pd.cut(df["change_m"], CHANGE_BINS_M, right=False, labels=False)
        for k, g in df.groupby(bins):
            lo, hi = _BIN_SPANS[int(k)]
            by_change.append({"from_m": lo, "to_m": hi, "frames": len(g),
                              "agreement": float(g["agree"].mean())})
    return {
        "frames": len(df),
        "agreement": float(df["agree"].mean()),
        "per_category": {m.value: float(df.loc[truth == m.value, "agree"].mean())
                         for m in MANEUVERS if (truth == m.value).any()},
        "boundary_agreement": float(df.loc[df["boundary"], "agree"].mean())
        if df["boundary"].any() else None,
        "interior_agreement": float(df.loc[~df["boundary"], "agree"].mean())
        if (~df["boundary"]).any() else None,
        "mirror_swap_rate": float(df["mirror_ok"].mean()),
        "blank_accuracy": float((df["blank_pred"] == truth).mean()),
        "noise_accuracy": float((df["noise_pred"] == truth).mean()),
        "shuffled_accuracy": float((df["shuf_pred"] == truth).mean()),
        "chance": float(truth.value_counts(normalize=True).max()),
        "balanced_agreement": _balanced(df["pred"], truth),
        "balanced_blank_accuracy": _balanced(df["blank_pred"], truth),
        "balanced_noise_accuracy": _balanced(df["noise_pred"], truth),
        "balanced_shuffled_accuracy": _balanced(df["shuf_pred"], truth),
        "balanced_chance": 1.0 / len(cats),
        "confidence": float(np.mean(df["conf"])),
        "blank_confidence": float(np.mean(df["blank_conf"])),
        "noise_confidence": float(np.mean(df["noise_conf"])),
        "shuffled_confidence": float(np.mean(df["shuf_conf"])),
        "flip_rate": flips / pairs if pairs else 0.0,
        "agreement_by_change_m": by_change,
        "nearest_ground_m": nearest_ground_m(),
    }


def faithfulness(model_dir: str | Path, drives: list[str | Path], every: int = 10,
                 batch: int = 16, seed: int = 0, progress: bool = True, question: str = WHY
                 ) -> tuple[dict, pd.DataFrame]:
    ex = Explainer(model_dir)
    df = explain_frames(ex, sample_frames(drives, every, ex.prev_offset_s), batch, seed,
                        progress, question)
    res = summarize(df)
    res.update(model=ex.config.kind, every=every, question=question)
    df["agree"] = df["pred"] == df["maneuver"]
    return res, df


def write_faithfulness_report(out: Path, results: dict[str, tuple[dict, pd.DataFrame]]) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    cats = [m.value for m in MANEUVERS]
    keys = ("frames", "agreement", "boundary_agreement", "interior_agreement",
            "mirror_swap_rate", "blank_accuracy", "noise_accuracy", "shuffled_accuracy",
            "chance", "balanced_agreement", "balanced_blank_accuracy",
            "balanced_noise_accuracy", "balanced_shuffled_accuracy", "balanced_chance",
            "confidence", "blank_confidence", "noise_confidence", "shuffled_confidence",
            "flip_rate")
    names = list(results)
    lines = ["# Faithfulness on the agent's drives", "",
             "| measure | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for k in keys:
        vals = [results[n][0].get(k) for n in names]
        lines.append(f"| {k} | " + " | ".join("" if v is None else (f"{v:.3f}" if
                                               isinstance(v, float) else str(v))
                                               for v in vals) + " |")
    for c in cats:
        vals = [results[n][0]["per_category"].get(c) for n in names]
        lines.append(f"| agreement: {c} | " + " | ".join("" if v is None else f"{v:.3f}"
                                                        for v in vals) + " |")
    lines += ["", "`chance`: always giving the most common logged maneuver. `balanced_`: the "
              "mean over categories, where chance is `balanced_chance`. The mirror swap rate "
              "counts mirrored frames whose answer is the original answer with left and right "
              "swapped. Flip rate: answers that change between consecutive explained frames "
              "of one maneuver segment."]
    first = results[names[0]][0]
    if first.get("agreement_by_change_m"):
        lines += ["", "### Agreement by distance to the nearest maneuver change", "",
                  "Distance along the route from the car's centre, where the logged maneuver "
                  "is taken, to the nearest change of maneuver; positive while the change is "
                  f"still ahead. The camera sees the road from {first['nearest_ground_m']:.1f}"
                  " m ahead, so just before a change the view already shows mostly the next "
                  "maneuver's road.", "",
                  "| distance (m) | " + " | ".join(f"{n} (frames, agreement)" for n in names)
                  + " |", "|---|" + "---|" * len(names)]
        got = {n: {(b["from_m"], b["to_m"]): b for b in results[n][0]["agreement_by_change_m"]}
               for n in names}
        for lo, hi in _BIN_SPANS:
            cells = [f"{b['frames']}, {b['agreement']:.3f}" if (b := got[n].get((lo, hi)))
                     else "" for n in names]
            span = (f"below {hi:g}" if lo is None else f"{lo:g} or more" if hi is None
                    else f"[{lo:g}, {hi:g})")
            lines.append(f"| {span} | " + " | ".join(cells) + " |")
    for n in names:
        res, df = results[n]
        fig, ax = plt.subplots(figsize=(12, 2.2))
        ep = df[(df["drive"] == df["drive"].iloc[0]) & (df["episode"] == df["episode"].iloc[0])]
        ax.scatter(ep["t_s"], [cats.index(m) for m in ep["maneuver"]], s=12, label="logged",
                   color="black")
        ax.scatter(ep["t_s"], [cats.index(m) + 0.2 if isinstance(m, str) else -1
                                     for m in ep["pred"]], s=12,
                   label="answer", color="C3")
        ax.set_yticks(range(len(cats)), cats, fontsize=6)
        ax.set_xlabel("time (s)")
        ax.legend(fontsize=7, loc="upper right")
        ax.set_title(f"{n}: logged maneuver and answered maneuver, one drive", fontsize=8)
        fig.tight_layout()
        fig.savefig(out / f"timeline_{n}.png", dpi=110)
        plt.close(fig)
        lines += ["", f"## {n}", "", f"![timeline](timeline_{n}.png)", "",
                  "Disagreements (drive, episode, frame, logged, answered):", ""]
        bad = df[~df["agree"]]
        lines += [f"- {r.drive} ep {r.episode} frame {r.frame}: {r.maneuver} -> {r.pred}"
                  for r in bad.itertuples()] or ["- none"]
        (out / f"faithfulness_{n}.json").write_text(json.dumps(res, indent=1))
    (out / "report.md").write_text("\n".join(lines) + "\n")
    return out / "report.md"
