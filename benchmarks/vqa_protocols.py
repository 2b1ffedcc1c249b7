"""Prints one JSON line per measured VQA figure of issues 6 and 7: the strong model on the
neutral and premise protocols (5000 frames, boundary extras, town01 training, test on held-out
town01 episodes and town02), its question-only baseline, the paraphrase split; then the
faithful recipe (previous frame 0.3 s back, the sky cut off, five answer heads) on the
neutral test and on the agent's own town02 drives, beside the paper architecture. About two
hours on 2 cores from nothing; every step is skipped when its result is already in --out,
so an interrupted run resumes.

    python benchmarks/vqa_protocols.py [--out runs/v3]    (from the repository root)
"""

import argparse
import json
from pathlib import Path

import torch

from whydrive.dataset.build import BuildConfig, build_dataset
from whydrive.drivelog.record import DriveConfig, record_drives
from whydrive.vqa.evaluate import evaluate_vqa
from whydrive.vqa.faithfulness import faithfulness, write_faithfulness_report
from whydrive.vqa.recipes import TrainConfig, config_for
from whydrive.vqa.train import train_vqa

AGENT = str(Path(__file__).resolve().parents[1] / "models" / "agent-town01")
# A drive resumes only under an identical config, model path included: the town01 drive is
# the one dataset_scale.py records (absolute path), the town02 ones were made with this one.
AGENT_REL = "models/agent-town01"
KEYS = ("n", "accuracy", "ci95", "per_town", "per_category", "ece", "baselines",
        "false_premise_corrected", "true_premise_answered")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="runs/v3")
    out = Path(ap.parse_args().out)
    torch.set_flush_denormal(True)
    drives = {
        # The same drive as benchmarks/dataset_scale.py records (46 routes, 30 frames/s).
        "drive-town01": DriveConfig(town="town01", driver="agent", model=AGENT, routes=46,
                                    seed=11),
        "drive-town02": DriveConfig(town="town02", driver="agent", model=AGENT_REL, routes=20,
                                    seed=2, fps=10, frames="jpeg", route_max_m=1200),
        "faith-drive-town02": DriveConfig(town="town02", driver="agent", model=AGENT_REL,
                                          routes=12, seed=21, frames="jpeg"),
    }
    for name, cfg in drives.items():
        record_drives(cfg, out / name, workers=2, progress=True)
    sources = [out / "drive-town01", out / "drive-town02"]
    for protocol in ("neutral", "premise"):
        ds = out / f"ds-{protocol}-5000b"
        if not (ds / "card.json").exists():
            build_dataset(sources, ds, BuildConfig(protocol=protocol, size="5000",
                                                   boundary_extra=0.4,
                                                   paraphrase=protocol == "neutral"))
        model = out / f"m-{protocol}-b"
        if not (model / "model.pt").exists():
            train_vqa(ds, model, config_for("strong"), TrainConfig())
        splits = ("test", "test_paraphrase") if protocol == "neutral" else ("test",)
        for split in splits:
            res = evaluate_vqa(model, ds, split, out / f"report-{protocol}-{split}",
                               baselines=split == "test" and protocol == "neutral",
                               which_baselines=("question_only",))
            print(json.dumps({"protocol": protocol, "split": split,
                              **{k: res[k] for k in KEYS if k in res}}), flush=True)
    # The faithful recipe: the previous frame 0.3 s back shows where the car is now from a
    # few metres behind; cutting the sky gives the road six rows of grid cells, not three.
    ds = out / "ds-neutral-5000-p3"
    if not (ds / "card.json").exists():
        build_dataset(sources, ds, BuildConfig(protocol="neutral", size="5000",
                                               boundary_extra=0.4, prev_offset_s=0.3))
    model = out / "m-faithful"
    if not (model / "model.pt").exists():
        train_vqa(ds, model, config_for("strong", crop_top=0.4, input_hw=(192, 448)),
                  TrainConfig(lr=3e-4, patience=2, members=5))
    for split in ("test", "test_paraphrase"):
        res = evaluate_vqa(model, ds, split, out / f"report-faithful-{split}", baselines=False)
        print(json.dumps({"model": "faithful", "split": split,
                          **{k: res[k] for k in KEYS if k in res}}), flush=True)
    paper = out / "m-paper-b"
    if not (paper / "model.pt").exists():
        train_vqa(out / "ds-neutral-5000b", paper, config_for("paper"), TrainConfig())
    results = {}
    for name, m in (("strong", model), ("paper", paper)):
        res, df = faithfulness(m, [out / "faith-drive-town02"], every=5)
        results[name] = (res, df)
        print(json.dumps({"faithfulness": name, **res}), flush=True)
    write_faithfulness_report(out / "faithfulness", results)


if __name__ == "__main__":
    main()
