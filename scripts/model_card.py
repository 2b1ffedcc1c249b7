"""Write a scene explainer's card (model.json) from its evaluation reports, and with --write
install it: the model, its reports and the card, into a model directory such as
models/vqa-scene-town01.

    python scripts/model_card.py --model runs/s26/v4 --data runs/scene-ds10 \\
        --test runs/s26/eval-test --paraphrase runs/s26/eval-para --faithfulness runs/s26/faith \\
        --commands runs/s26/commands.txt --made-by "..." \\
        --previous models/vqa-scene-town01 --previous-test runs/s26/eval-committed \\
        --latency runs/s26/latency.jsonl --dashboard runs/s26/serve_load.json \\
        --write models/vqa-scene-town01

Without --write it prints the card. Every figure is read from a report that `whydrive vqa
evaluate` or `whydrive vqa faithfulness` wrote; none is typed in.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

CARD_FORMAT, CARD_VERSION = "whydrive.vqa-model-card", 1
MAX_BYTES = 25 * 2**20
"""The committed scene explainer's size limit (tests/test_scene_explainer.py)."""


def _read(path: Path, name: str) -> dict:
    f = path if path.is_file() or path.suffix == ".json" else path / name  # or its directory
    try:
        return json.loads(f.read_text())
    except FileNotFoundError:
        raise SystemExit(f"{f}: not found; expected the {name} a whydrive report writes") from None
    except json.JSONDecodeError as e:
        raise SystemExit(f"{f}: not JSON ({e}); expected the {name} a whydrive report "
                         f"writes") from None


def _r4(x) -> float | None:
    return None if x is None else round(float(x), 4)


def _families(m: dict) -> dict:
    return {k: _r4(v["accuracy"]) for k, v in m["per_family"].items()}


def evaluation_figures(test: dict, para: dict | None) -> dict:
    """The test split's figures (and the paraphrase split's, when given) from the metrics.json
    of `whydrive vqa evaluate`."""
    fam = _families(test)
    figs = {
        "overall": test["accuracy"], "overall_ci95_segments": test.get("ci95_segments"),
        "per_family": fam, "min_family": min(fam, key=fam.get),
        "baselines_per_family": {k: {"model": _r4(v["accuracy"]),
                                     "question_only": _r4(v.get("question_only")),
                                     "image_only": _r4(v.get("image_only")),
                                     "majority": _r4(v.get("majority")),
                                     "split_majority": _r4(v.get("split_majority"))}
                                 for k, v in test["per_family"].items()},
        "baselines": test.get("baselines"),
        "pointing": test["grounding"]["pointing"],
        "pointing_strict": test["grounding"]["pointing_strict"],
        "box_iou_0.5": test["grounding"]["iou_at_least_0.5"],
        "unanswerable_refused": test["refusal"]["unanswerable_refused"],
        "answerable_refused": test["refusal"]["answerable_refused"],
        "ece": test.get("ece"),
    }
    if all(v.get("question_only") is not None for v in test["per_family"].values()):
        figs["question_only_minus_majority"] = {
            k: _r4(v["question_only"] - v["majority"]) for k, v in test["per_family"].items()}
    if para is not None:
        figs.update({
            "paraphrase": para["accuracy"],
            "paraphrase_drop_points": round(100 * (test["accuracy"] - para["accuracy"]), 2),
            "paraphrase_per_family": _families(para),
            "paraphrase_unanswerable_refused": para["refusal"]["unanswerable_refused"],
            "paraphrase_answerable_refused": para["refusal"]["answerable_refused"]})
    return figs


def faithfulness_figures(faith: dict) -> dict:
    """The agent-drive figures from the scene_faithfulness.json of `whydrive vqa
    faithfulness --protocol scene`."""
    cf = faith["counterfactual"]
    return {
        "cause_agreement_agent": faith["cause_agreement"],
        "cause_agreement_per_cause": faith["cause_agreement_per_cause"],
        "causal_faithfulness": cf["causal_faithfulness"],
        "causal_faithfulness_all_frames": cf.get("causal_faithfulness_all_frames"),
        "causal_faithfulness_per_cause_in_view": {k: v["changed_in_view"]
                                                  for k, v in cf["per_cause"].items()},
        "frames_cause_in_view": cf.get("frames_cause_in_view"),
        "agent_changes_action": cf.get("agent_changes_action"),
        "no_cause_in_view": cf.get("no_cause_in_view"),
        # Since the whole hazard is removed (a lead car with its queue): the one actor alone.
        "frames_hazard_wider": cf.get("frames_hazard_wider"),
        "causal_faithfulness_actor_alone": cf.get("causal_faithfulness_actor_alone"),
        "maneuver_agreement": (faith.get("maneuver") or {}).get("agreement"),
        "mirror_swap_rate": (faith.get("maneuver") or {}).get("mirror_swap_rate"),
    }


LATENCY_KEYS = {"p95_ms_streaming": "latency_ms_p95",
                "p95_ms_new_question": "cold_question_latency_ms_p95",
                "p95_ms_both_frames_through_cnn": "cold_latency_ms_p95"}


def latency_figures(path: Path) -> list[dict]:
    """Each run of benchmarks/vqa_latency.py (a JSON line per model) in `path`."""
    runs = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            r = json.loads(line)
        except json.JSONDecodeError as e:
            raise SystemExit(f"{path}: line {n} is not JSON ({e}); expected the lines "
                             f"benchmarks/vqa_latency.py prints") from None
        runs.append({"model": r.get("model_dir", r.get("model")),
                     **{k: r[v] for k, v in LATENCY_KEYS.items() if v in r},
                     "stages_ms": r.get("stages")})
    return runs


def build_card(a: argparse.Namespace) -> dict:
    test = _read(a.test, "metrics.json")
    para = _read(a.paraphrase, "metrics.json") if a.paraphrase else None
    figs = {"model": str(a.model), "data": str(a.data), **evaluation_figures(test, para)}
    if a.faithfulness:
        figs.update(faithfulness_figures(_read(a.faithfulness, "scene_faithfulness.json")))
    calibration = _answer_types_calibration(a.model / "model.pt")
    if calibration:
        figs["answer_types"] = calibration
    info = _read(a.data / "meta", "info.json")
    card = {
        "format": CARD_FORMAT, "version": CARD_VERSION, "made_by": a.made_by,
        "commands": [c for c in a.commands.read_text().splitlines() if c.strip()],
        "git_commit_at_training": _git_head(),
        "dataset_card": {k: info.get(k) for k in ("protocol", "scene_version", "seed", "size",
                                                  "config", "counterfactual", "families")},
        "figures": figs,
    }
    if a.agent_drives:
        card["agent_drives"] = a.agent_drives
    if a.previous:
        old = _read(a.previous, "model.json")
        on_split: dict = {}
        if a.previous_test:
            ptest = _read(a.previous_test, "metrics.json")
            ppara = _read(a.previous_paraphrase, "metrics.json") if a.previous_paraphrase else None
            on_split.update(evaluation_figures(ptest, ppara))
        if a.previous_faithfulness:
            on_split.update(faithfulness_figures(
                _read(a.previous_faithfulness, "scene_faithfulness.json")))
        card["replaces"] = {"model": (old.get("figures") or {}).get("model"),
                            "made_by": old.get("made_by"), "figures": old.get("figures"),
                            "on_this_split": on_split}
    if a.latency:
        card["latency"] = {"runs": latency_figures(a.latency),
                           "command": "python benchmarks/vqa_latency.py NEW OLD --runs 60 "
                                      "--repeats 3 --stages"}
    if a.dashboard:
        d = _read(a.dashboard, "serve_load.json")
        card["dashboard_load"] = {k: d.get(k) for k in ("clients", "requests", "errors",
                                                        "latency_ms_p50", "latency_ms_p95",
                                                        "log_verified", "median_of")}
    return card


def _answer_types_calibration(path: Path) -> dict | None:
    """How the checkpoint's answer types were fitted (`vqa.answer_types`), if it has them."""
    import torch

    if not path.exists():
        raise SystemExit(f"{path}: not found; expected the model.pt of `whydrive vqa train`")
    at = torch.load(path, map_location="cpu", weights_only=False).get("answer_types")
    return at.get("calibration") if isinstance(at, dict) else None


def _git_head() -> str:
    return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                          text=True).stdout.strip()


def install(card: dict, a: argparse.Namespace) -> int:
    """The model, its reports (figures and JSON, not the per-question CSVs) and the card into
    `a.write`; returns the directory's size in bytes."""
    dst: Path = a.write
    dst.mkdir(parents=True, exist_ok=True)
    for name in ("model.pt", "config.json"):
        shutil.copy2(a.model / name, dst / name)
    for split, src in (("test", a.test), ("test_paraphrase", a.paraphrase),
                       ("faithfulness", a.faithfulness)):
        d = dst / "report" / split
        shutil.rmtree(d, ignore_errors=True)
        if src is None:
            continue
        d.mkdir(parents=True)
        for p in src.iterdir():
            if p.is_file() and p.suffix != ".csv":
                shutil.copy2(p, d / p.name)
    (dst / "model.json").write_text(json.dumps(card, indent=1) + "\n")
    return sum(p.stat().st_size for p in dst.rglob("*") if p.is_file())


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", type=Path, required=True, help="the trained run (model.pt)")
    ap.add_argument("--data", type=Path, required=True, help="the scene dataset it trained on")
    ap.add_argument("--test", type=Path, required=True, help="vqa evaluate --split test's out")
    ap.add_argument("--paraphrase", type=Path, help="vqa evaluate --split test_paraphrase's out")
    ap.add_argument("--faithfulness", type=Path, help="vqa faithfulness --protocol scene's out")
    ap.add_argument("--commands", type=Path, required=True,
                    help="a text file: the commands that made the model, one a line")
    ap.add_argument("--made-by", required=True, help="a sentence: what the recipe is")
    ap.add_argument("--agent-drives", help="a sentence: the drives faithfulness ran on")
    ap.add_argument("--previous", type=Path, help="the directory of the model replaced")
    ap.add_argument("--previous-test", type=Path)
    ap.add_argument("--previous-paraphrase", type=Path)
    ap.add_argument("--previous-faithfulness", type=Path)
    ap.add_argument("--latency", type=Path, help="benchmarks/vqa_latency.py's JSON lines")
    ap.add_argument("--dashboard", type=Path, help="benchmarks/serve_load.py's JSON")
    ap.add_argument("--write", type=Path, help="install model, reports and card here")
    a = ap.parse_args(argv)
    card = build_card(a)
    if a.write is None:
        print(json.dumps(card, indent=1))
        return
    size = install(card, a)
    print(json.dumps({"written": str(a.write), "bytes": size}))
    if size > MAX_BYTES:
        sys.exit(f"{a.write}: {size / 2**20:.1f} MiB, over the committed explainer's "
                 f"{MAX_BYTES // 2**20} MiB")


if __name__ == "__main__":
    main()
