"""Issue 17's question-only bar alone, as one JSON line: the question-only baseline trained
as `vqa evaluate` trains it (kept in MODEL/baselines/question_only, reused while its
configs and dataset match), scored per family on the test split against the majority
answer of the training split. Cheaper than `benchmarks/scene_explainer.py`, which also
trains the image-only baseline (as long as the model itself).

    python benchmarks/scene_question_only.py runs/s18/fine runs/scene-ds3
"""
from __future__ import annotations

import argparse
import json
from collections import Counter
from dataclasses import replace
from pathlib import Path

from whydrive.config import from_dict
from whydrive.vqa.checkpoint import load_checkpoint
from whydrive.vqa.data import read_split
from whydrive.vqa.models import ModelConfig
from whydrive.vqa.recipes import TrainConfig, baseline
from whydrive.vqa.scene_eval import baseline_model, predict_scene, score_scene


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("model", type=Path)
    ap.add_argument("data", type=Path)
    a = ap.parse_args(argv)
    _, ckpt = load_checkpoint(a.model)
    mcfg = from_dict(ModelConfig, ckpt["model_config"])
    # As evaluate_scene trains its baselines: one head, from scratch, no image swap.
    tcfg = replace(from_dict(TrainConfig, ckpt["train_config"]), members=1, image_swap=0.0,
                   init=None)
    bm, b = baseline_model(a.model, a.data, baseline(mcfg, "question_only"), tcfg,
                           "question_only", True)
    items = read_split(a.data, "test")
    bp, _ = predict_scene(bm, b, a.data, items, False)
    res = score_scene(items, bp, b["answers"])
    train = read_split(a.data, "train")
    out = {}
    for f, row in res["per_family"].items():
        top = Counter(i.answer for i in train if i.family == f).most_common(1)[0][0]
        fam = [i for i in items if i.family == f]
        maj = sum(i.answer == top for i in fam) / len(fam)
        out[f] = {"question_only": round(row["accuracy"], 4), "majority": round(maj, 4),
                  "minus_majority_points": round(100 * (row["accuracy"] - maj), 2)}
    print(json.dumps({"model": str(a.model), "data": str(a.data),
                      "question_only": res["accuracy"], "per_family": out}))


if __name__ == "__main__":
    main()
