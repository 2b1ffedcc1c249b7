"""Issue 17's measured bars for one scene explainer, as one JSON line: the scene protocol's
test split (per family, with question-only, image-only and majority beside it), the
held-out paraphrase split, grounding, refusals, and the faithfulness on the agent's drives
(cause agreement, the answer changing when its cause is removed, the maneuver part).

    python benchmarks/scene_explainer.py --model runs/s17/m0 --data runs/scene-ds \\
        --drives runs/causes-town02-agent-c495 --out runs/s17/bars-m0

Baselines are trained once and kept beside the model (MODEL/baselines/); the faithfulness
report is read from --faithfulness when given (a `vqa faithfulness --protocol scene` run),
else run here.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from whydrive.vqa.scene_eval import evaluate_scene


def bars(test: dict, para: dict, faith: dict | None, card: dict | None = None) -> dict:
    fam = test["per_family"]
    out = {
        "overall": test["accuracy"], "overall_ci95_segments": test["ci95_segments"],
        "per_family": {f: round(r["accuracy"], 4) for f, r in fam.items()},
        "min_family": min(fam, key=lambda f: fam[f]["accuracy"]),
        "question_only_minus_majority": {f: round(r["question_only"] - r["majority"], 4)
                                         for f, r in fam.items() if "question_only" in r},
        "paraphrase": para["accuracy"],
        "paraphrase_drop_points": round(100 * (test["accuracy"] - para["accuracy"]), 2),
        "pointing": test.get("grounding", {}).get("pointing"),
        "pointing_strict": test.get("grounding", {}).get("pointing_strict"),
        "box_iou_0.5": test.get("grounding", {}).get("iou_at_least_0.5"),
        "unanswerable_refused": test["refusal"]["unanswerable_refused"],
        "answerable_refused": test["refusal"]["answerable_refused"],
        "paraphrase_unanswerable_refused": para["refusal"]["unanswerable_refused"],
        "paraphrase_answerable_refused": para["refusal"]["answerable_refused"]}
    if card:
        # What the test split's words could give at best (the dataset card's ceiling): an
        # upper bound for every question-only model, beside its own majority share.
        fams = card.get("families", {}).get("test", {})
        out["question_only_ceiling_minus_majority"] = {
            f: round(st["question_only_ceiling"] - st["majority_share"], 4)
            for f, st in fams.items() if "question_only_ceiling" in st}
    if faith:
        cf = faith.get("counterfactual") or {}
        out.update(cause_agreement_agent=faith["cause_agreement"],
                   causal_faithfulness=cf.get("causal_faithfulness"),
                   causal_faithfulness_all_frames=cf.get("causal_faithfulness_all_frames"),
                   no_cause_in_view=cf.get("no_cause_in_view"),
                   agent_changes_action=cf.get("agent_changes_action"),
                   maneuver_agreement=(faith.get("maneuver") or {}).get("agreement"),
                   mirror_swap_rate=(faith.get("maneuver") or {}).get("mirror_swap_rate"))
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", required=True)
    ap.add_argument("--data", required=True)
    ap.add_argument("--drives", action="append", default=[])
    ap.add_argument("--faithfulness", help="a scene_faithfulness.json already measured")
    ap.add_argument("--every", type=int, default=10)
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    out = Path(a.out)
    test = evaluate_scene(a.model, a.data, "test", out / "test", baselines=True,
                          progress=False)
    para = evaluate_scene(a.model, a.data, "test_paraphrase", out / "test_paraphrase",
                          baselines=False, progress=False)
    faith = None
    if a.faithfulness:
        faith = json.loads(Path(a.faithfulness).read_text())
    elif a.drives:
        from whydrive.vqa.faithfulness import SCENE_ACTION, faithfulness
        from whydrive.vqa.scene_faithfulness import scene_faithfulness, write_scene_faithfulness

        res, df = scene_faithfulness(a.model, a.drives, every=a.every, progress=False)
        man, _ = faithfulness(a.model, a.drives, every=a.every, progress=False,
                              question=SCENE_ACTION)
        write_scene_faithfulness(out / "faithfulness", res, df, man)
        faith = {**res, "maneuver": man}
    card_path = Path(a.data) / "card.json"
    card = json.loads(card_path.read_text()) if card_path.exists() else None
    print(json.dumps({"model": a.model, "data": a.data, **bars(test, para, faith, card)}))


if __name__ == "__main__":
    main()
