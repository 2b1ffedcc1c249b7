"""The default explainer and its spread over seeds. The default strong model is three answer
heads trained from seeds 0, 1 and 2 on the same image features, answering together; this
trains it (seed 0: heads 0-2), evaluates it, and evaluates each head alone, which is a
single-head model of seed 0, 1 and 2: the mean and spread over seeds. `--ensembles N` also
trains the whole default from seeds 3, 6, ... (heads 3-5, 6-8, ...) for N ensembles in all,
giving the ensemble's own spread where there is time for it (about 30 min each here).
Prints one JSON line per model and a summary line; `--commit-to models/vqa-town01` copies
the seed-0 model, its evaluation report and a `model.json` naming every command that made
it.

Every step is a `whydrive` command (printed as it runs, recorded in model.json) and is
skipped when its result is already in --out, so an interrupted run resumes:

    python benchmarks/vqa_seeds.py --out runs/v5 [--ensembles 1] [--commit-to models/vqa-town01]

About an hour on 2 cores from nothing (drives 7 min, image features 20 min, three heads 30).
"""

from __future__ import annotations

import argparse
import json
import shlex
import shutil
import statistics
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
WHYDRIVE = str(Path(sys.executable).parent / "whydrive")
# Seeds 101/102 are used nowhere else (the demo drives seed 7, the older benchmarks 2, 11
# and 21), so the demo's frames are fresh to the committed model.
DRIVES = {
    "drive-town01": ["--town", "town01", "--driver", "agent", "--routes", "40", "--seed", "101",
                     "--no-video", "--workers", "2"],
    "drive-town02": ["--town", "town02", "--driver", "agent", "--routes", "20", "--seed", "102",
                     "--fps", "10", "--route-max-m", "1200", "--no-video", "--workers", "2"],
}
DATASET = ["--protocol", "neutral", "--size", "5000"]
KEYS = ("n", "accuracy", "ci95", "ci95_segments", "segments", "per_town", "per_category", "ece",
        "baselines")


def run(cmd: list[str], log: list[str], capture: bool = False) -> str:
    shown = "whydrive " + shlex.join(cmd)
    log.append(shown)
    print(f"$ {shown}", file=sys.stderr, flush=True)
    res = subprocess.run([WHYDRIVE, *cmd], cwd=REPO, check=True, text=True,
                         stdout=subprocess.PIPE if capture else None)
    return res.stdout if capture else ""


def spread(values: list[float]) -> dict:
    return {"mean": round(statistics.mean(values), 4),
            "std": round(statistics.stdev(values), 4) if len(values) > 1 else 0.0,
            "min": round(min(values), 4), "max": round(max(values), 4),
            "values": [round(v, 4) for v in values]}


def split_member(ensemble: Path, k: int, dest: Path) -> None:
    """Head k of an ensemble checkpoint as a single-head checkpoint (temperature 1: its own
    was never fitted, so only its accuracy is comparable, not its calibration)."""
    import torch

    ckpt = torch.load(ensemble / "model.pt", map_location="cpu", weights_only=False)
    prefix = f"members.{k}."
    single = dict(ckpt, members=1, temperature=1.0, history=ckpt["history"][k],
                  best_epoch=ckpt["best_epoch"][k],
                  state_dict={n.removeprefix(prefix): v for n, v in ckpt["state_dict"].items()
                              if n.startswith(prefix)},
                  train_config=dict(ckpt["train_config"], members=1,
                                    seed=ckpt["train_config"]["seed"] + k))
    dest.mkdir(parents=True, exist_ok=True)
    torch.save(single, dest / "model.pt")


def evaluate(model: Path, ds: Path, name: str, out: Path, commands: list[str] | None,
             baselines: bool) -> dict:
    row = {"model": name}
    for split in ("test", "test_paraphrase"):
        metrics = out / f"report-{name}-{split}" / "metrics.json"
        if not metrics.exists():
            flags = ["--baselines"] if baselines and split == "test" else ["--no-baselines"]
            run(["vqa", "evaluate", "--model", str(model), "--data", str(ds), "--split",
                 split, *flags, "--out", str(metrics.parent), "--json"],
                commands if commands is not None else [], capture=True)
        res = json.loads(metrics.read_text())
        row[split] = {k: res[k] for k in KEYS if k in res}
    print(json.dumps(row), flush=True)
    return row


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="runs/v5")
    ap.add_argument("--ensembles", type=int, default=1)
    ap.add_argument("--commit-to", default=None)
    ap.add_argument("--baselines", action=argparse.BooleanOptionalAction, default=True,
                    help="train the seed-0 model's question-only and image-only baselines")
    ap.add_argument("--image-encoder", default=None,
                    help="vqa train's --image-encoder (default: its own default)")
    args = ap.parse_args()
    out = Path(args.out)
    commands: list[str] = []
    for name, flags in DRIVES.items():
        cmd = ["drive", *flags, "--out", str(out / name)]
        routes = int(flags[flags.index("--routes") + 1])
        if len(list((out / name / "meta" / "episodes").glob("*.json"))) >= routes:
            commands.append("whydrive " + shlex.join(cmd))  # recorded already
        else:
            run(cmd, commands)
    ds = out / "ds-neutral-5000"
    build = ["dataset", "build", "--drives", str(out / "drive-town01"), "--drives",
             str(out / "drive-town02"), *DATASET, "--out", str(ds)]
    if not (ds / "card.json").exists():
        run(build, commands)
    else:
        commands.append("whydrive " + shlex.join(build))
    ensembles, heads = [], []
    for e in range(args.ensembles):
        seed = 3 * e
        model = out / f"m-seed{seed}"
        train = ["vqa", "train", "--data", str(ds), "--model", "strong", "--seed", str(seed),
                 *(["--image-encoder", args.image_encoder] if args.image_encoder else []),
                 "--out", str(model)]
        if not (model / "model.pt").exists():
            run(train, commands if e == 0 else [])
        elif e == 0:
            commands.append("whydrive " + shlex.join(train))
        ensembles.append(evaluate(model, ds, f"seed{seed}", out, commands if e == 0 else None,
                                  baselines=e == 0 and args.baselines))
        if e == 0:
            for k in range(3):
                single = out / f"m-seed0-head{k}"
                if not (single / "model.pt").exists():
                    split_member(model, k, single)
                heads.append(evaluate(single, ds, f"seed0-head{k}", out, None, False))

    def over(rows: list[dict]) -> dict:
        return {
            "n": len(rows),
            "neutral_test": spread([r["test"]["accuracy"] for r in rows]),
            "neutral_test_town02": spread([r["test"]["per_town"]["town02"] for r in rows]),
            "paraphrase": spread([r["test_paraphrase"]["accuracy"] for r in rows]),
            "per_category": {c: spread([r["test"]["per_category"][c] for r in rows])
                             for c in rows[0]["test"]["per_category"]},
        }

    summary = {"default_ensembles": over(ensembles), "single_heads_seeds_0_1_2": over(heads),
               "seed0": ensembles[0]}
    (out / "seeds.json").write_text(json.dumps({"summary": summary, "ensembles": ensembles,
                                                "heads": heads}, indent=1))
    print(json.dumps({"summary": summary}), flush=True)
    if args.commit_to:
        commit(Path(args.commit_to), out, commands, summary, ensembles[0])


def commit(dest: Path, out: Path, commands: list[str], summary: dict, seed0: dict) -> None:
    """Copy the seed-0 model and its report to `dest`, with a model.json saying how."""
    dest.mkdir(parents=True, exist_ok=True)
    shutil.copy2(out / "m-seed0" / "model.pt", dest / "model.pt")
    shutil.copy2(out / "m-seed0" / "config.json", dest / "config.json")
    report = dest / "report"
    if report.exists():
        shutil.rmtree(report)
    shutil.copytree(out / "report-seed0-test", report,
                    ignore=shutil.ignore_patterns("*.jsonl", "*.csv"))
    card = json.loads((out / "ds-neutral-5000" / "card.json").read_text())
    git = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, text=True,
                         capture_output=True).stdout.strip()
    meta = {"format": "whydrive.vqa-model-card", "version": 1,
            "made_by": " ".join(["python", "benchmarks/vqa_seeds.py", *sys.argv[1:]]),
            "commands": commands, "git_commit_at_training": git,
            "dataset_card": card, "test": seed0["test"], "test_paraphrase":
            seed0["test_paraphrase"], "over_seeds": summary}
    (dest / "model.json").write_text(json.dumps(meta, indent=1))
    print(f"committed explainer in {dest}", file=sys.stderr)


if __name__ == "__main__":
    main()
