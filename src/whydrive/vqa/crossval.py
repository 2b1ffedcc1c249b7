"""K-fold cross-validation by segment, for datasets too small for a held-out town (the
authors' 250 CARLA frames: 5 segments of 10 frames per category, PAPER.md section 2).

Fold k tests on the k-th segment of every category (sorted by name) and trains on the rest,
so no test frame has a neighbour from its own segment in training. The fold splits are
written beside the dataset's own (`cv<K>-<k>-train.csv`, `cv<K>-<k>-test.csv`), so the
image-feature cache is shared by all folds.
"""

from __future__ import annotations

import csv
import json
import statistics
from dataclasses import replace
from pathlib import Path

from whydrive.vqa.evaluate import evaluate_vqa, wilson
from whydrive.vqa.models import ModelConfig
from whydrive.vqa.recipes import TrainConfig, baseline
from whydrive.vqa.train import train_vqa


def fold_splits(data: str | Path, split: str, folds: int) -> list[tuple[str, str]]:
    """Write the folds' train/test CSVs; returns their split names."""
    data = Path(data)
    path = data / f"{split}.csv"
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        fields = list(reader.fieldnames or [])
        rows = list(reader)
    if not rows or "Segment" not in fields or "Category" not in fields:
        raise ValueError(f"{path}: needs rows with Segment and Category columns")
    by_cat: dict[str, list[str]] = {}
    for r in rows:
        segs = by_cat.setdefault(r["Category"], [])
        if r["Segment"] not in segs:
            segs.append(r["Segment"])
    fold_of = {}
    for cat, segs in by_cat.items():
        if len(segs) < folds:
            raise ValueError(f"{path}: category {cat!r} has {len(segs)} segments, fewer than "
                             f"the {folds} folds")
        for i, seg in enumerate(sorted(segs)):
            fold_of[seg] = i % folds
    names = []
    for k in range(folds):
        pair = (f"cv{folds}-{k}-train", f"cv{folds}-{k}-test")
        for name, in_test in zip(pair, (False, True), strict=True):
            with (data / f"{name}.csv").open("w", newline="") as f:
                w = csv.DictWriter(f, fieldnames=fields)
                w.writeheader()
                w.writerows(r for r in rows if (fold_of[r["Segment"]] == k) == in_test)
        names.append(pair)
    return names


def cross_validate(data: str | Path, out: str | Path, mcfg: ModelConfig, tcfg: TrainConfig,
                   split: str = "all", folds: int = 5, baselines: bool = True,
                   progress: bool = True) -> dict:
    """Train and score one model per fold (and its question-only baseline); the summary
    goes to `out/crossval.json`, each fold's report to `out/fold<k>/`."""
    data, out = Path(data), Path(out)
    out.mkdir(parents=True, exist_ok=True)
    per_fold, q_only, correct, total = [], [], 0, 0
    for k, (train_split, test_split) in enumerate(fold_splits(data, split, folds)):
        fold_cfg = replace(tcfg, split=train_split, seed=tcfg.seed + k)
        train_vqa(data, out / f"fold{k}", mcfg, fold_cfg, progress=progress)
        res = evaluate_vqa(out / f"fold{k}", data, test_split, out / f"fold{k}" / "report",
                           baselines=False, progress=progress)
        per_fold.append({"fold": k, "n": res["n"], "accuracy": res["accuracy"],
                         "per_category": res["per_category"]})
        correct += res["correct"]
        total += res["n"]
        if baselines:
            # From scratch: the baseline says what the questions alone give on this data.
            train_vqa(data, out / f"fold{k}-question-only", baseline(mcfg, "question_only"),
                      replace(fold_cfg, init=None), progress=progress)
            rb = evaluate_vqa(out / f"fold{k}-question-only", data, test_split, None,
                              baselines=False, progress=progress)
            q_only.append(rb["accuracy"])
    accs = [f["accuracy"] for f in per_fold]
    summary = {"folds": folds, "model": mcfg.kind, "data": str(data), "split": split,
               "n": total, "accuracy": correct / total, "ci95": list(wilson(correct, total)),
               "fold_accuracy_mean": statistics.mean(accs),
               "fold_accuracy_sd": statistics.stdev(accs) if len(accs) > 1 else 0.0,
               "per_fold": per_fold}
    if q_only:
        summary["question_only_accuracy_mean"] = statistics.mean(q_only)
    (out / "crossval.json").write_text(json.dumps(summary, indent=1))
    return summary
