"""Issue 17's question-only bar alone, as one JSON line: the question-only baseline trained
as `vqa evaluate` trains it (kept in MODEL/baselines/question_only, reused while its
configs and dataset match), scored per family on the test split against the majority
answer of the training split. Cheaper than `benchmarks/scene_explainer.py`, which also
trains the image-only baseline (as long as the model itself).

    python benchmarks/scene_question_only.py runs/s18/fine runs/scene-ds3
"""
import json
import sys
from collections import Counter
from dataclasses import replace
from pathlib import Path

from whydrive.vqa.data import read_split
from whydrive.vqa.models import ModelConfig
from whydrive.vqa.scene_eval import baseline_model, predict_scene, score_scene
from whydrive.vqa.train import TrainConfig, baseline, load_checkpoint
from whydrive.config import from_dict

model_dir, data = Path(sys.argv[1]), Path(sys.argv[2])
_, ckpt = load_checkpoint(model_dir)
mcfg = from_dict(ModelConfig, ckpt["model_config"])
tcfg = replace(from_dict(TrainConfig, ckpt["train_config"]), members=1, image_swap=0.0, init=None)
bm, b = baseline_model(model_dir, data, baseline(mcfg, "question_only"), tcfg, "question_only", True)
items = read_split(data, "test")
bp, _ = predict_scene(bm, b, data, items, False)
res = score_scene(items, bp, b["answers"])
train = read_split(data, "train")
out = {}
for f, row in res["per_family"].items():
    top = Counter(i.answer for i in train if i.family == f).most_common(1)[0][0]
    fam = [i for i in items if i.family == f]
    maj = sum(i.answer == top for i in fam) / len(fam)
    out[f] = {"question_only": round(row["accuracy"], 4), "majority": round(maj, 4),
              "minus_majority_points": round(100 * (row["accuracy"] - maj), 2)}
print(json.dumps({"question_only": res["accuracy"], "per_family": out}))
