"""scripts/model_card.py: the committed scene explainer's card is what its own reports say."""

import importlib.util
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _card_module():
    spec = importlib.util.spec_from_file_location("model_card", ROOT / "scripts/model_card.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_committed_cards_figures_are_its_reports():
    from whydrive.paths import SCENE_VQA_DIR

    mc = _card_module()
    rep = SCENE_VQA_DIR / "report"
    card = json.loads((SCENE_VQA_DIR / "model.json").read_text())["figures"]
    test = json.loads((rep / "test/metrics.json").read_text())
    para = json.loads((rep / "test_paraphrase/metrics.json").read_text())
    faith = json.loads((rep / "faithfulness/scene_faithfulness.json").read_text())
    figs = {**mc.evaluation_figures(test, para), **mc.faithfulness_figures(faith)}
    for key in ("overall", "per_family", "min_family", "pointing", "pointing_strict",
                "unanswerable_refused", "answerable_refused", "paraphrase",
                "paraphrase_per_family", "paraphrase_drop_points", "cause_agreement_agent",
                "cause_agreement_per_cause", "causal_faithfulness",
                "causal_faithfulness_per_cause_in_view"):
        assert figs[key] == card[key], key


def test_the_card_writer_refuses_a_missing_report_by_name(tmp_path):
    mc = _card_module()
    (tmp_path / "commands.txt").write_text("whydrive vqa train ...\n")
    with pytest.raises(SystemExit, match="metrics.json: not found"):
        mc.main(["--model", str(tmp_path), "--data", str(tmp_path), "--test",
                 str(tmp_path / "nowhere"), "--commands", str(tmp_path / "commands.txt"),
                 "--made-by", "a test"])
    bad = tmp_path / "lat.jsonl"
    bad.write_text('{"model": "x"}\nnot json\n')
    with pytest.raises(SystemExit, match="line 2 is not JSON"):
        mc.latency_figures(bad)
