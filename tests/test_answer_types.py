"""Answer types: a question's family, read from its words, decides which answers it can take;
the image decides among them."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from whydrive.dataset.scene import REFUSAL, T, template_key
from whydrive.vqa.answer_types import AnswerTypes, fit_answer_types
from whydrive.vqa.data import read_split
from whydrive.vqa.encoders import SentenceEmbeddings, load_rgb

ANSWERS = ["Yes.", "No.", "Because the traffic light is red.", "Because nothing is in its way.",
           "The car is standing still on a straight road.", "The car is stopping on a straight "
           "road.", "2.", "3 or more.", REFUSAL]
FAMILY_ANSWERS = {"exist": ["Yes.", "No."], "cause": ANSWERS[2:4], "action": ANSWERS[4:6],
                  "count": ["2.", "3 or more."], "unanswerable": [REFUSAL]}
KEYS = {"exist": ("exist_ped", "exist_car", "exist_light"), "cause": ("cause",),
        "action": ("action",), "count": ("count_car", "count_ped"),
        "unanswerable": ("unanswerable",)}


@pytest.fixture(scope="module")
def emb():
    return SentenceEmbeddings()


@pytest.fixture(scope="module")
def types(emb):
    """Fitted on the training phrasings of five families, each question with each of its
    family's answers."""
    qs, kinds, fams, ans = [], [], [], []
    for fam, keys in KEYS.items():
        for key in keys:
            for q in T[key][0]:
                for a in FAMILY_ANSWERS[fam]:
                    qs.append(q)
                    kinds.append(template_key(q))
                    fams.append(fam)
                    ans.append(a)
    return fit_answer_types(qs, kinds, fams, ans, lambda x: emb(x).numpy(), ANSWERS)


def test_a_question_keeps_only_its_familys_answers_in_the_images_proportions(types, emb):
    q = emb(["Is there a car ahead?", "Count the pedestrians in view."]).numpy()
    assert types.family(q) == ["exist", "count"]
    # The head likes an action answer for a yes/no question: the answer types move the
    # mass onto yes and no, in the proportions the head gave them.
    probs = np.full((2, len(ANSWERS)), 0.02)
    probs[:, 4], probs[:, 0], probs[:, 1], probs[:, 7] = 0.6, 0.1, 0.05, 0.05
    probs /= probs.sum(1, keepdims=True)
    out = types.apply(probs, q)
    assert np.allclose(out.sum(1), 1.0)
    assert ANSWERS[out[0].argmax()] == "Yes." and out[0, 0] / out[0, 1] == pytest.approx(2.0)
    assert ANSWERS[out[1].argmax()] == "3 or more."  # a held-out count phrasing
    # Before, the count answers held 0.08 of the held-out count question's mass.
    assert out[0, :2].sum() > 0.95 and out[1, 6:8].sum() > 0.8
    # Stored and loaded, it gives the same answers (embeddings kept as float16).
    again = AnswerTypes.from_dict(types.to_dict())
    assert np.allclose(again.apply(probs, q), out, atol=1e-3)


def test_the_temperature_is_fitted_on_what_fresh_phrasings_reach(types):
    cal = types.calibration
    assert cal["questions"] == len(types.questions) == len(set(types.questions))
    assert 1e-3 <= types.tau <= 1.0 and types.tau == cal["tau"]
    assert 0.0 <= cal["left_out_family_accuracy"] <= 1.0
    # The families' answer sets are those the training questions had, and no more.
    for fam, answers in FAMILY_ANSWERS.items():
        row = types.allowed[types.families.index(fam)]
        assert sorted(np.asarray(ANSWERS)[row]) == sorted(answers)


def test_answer_types_refuse_bad_training_data(emb):
    embed = lambda x: emb(x).numpy()  # noqa: E731
    assert fit_answer_types(["Is there a car ahead?"], ["exist_car"], ["exist"], ["Yes."],
                            embed, ANSWERS) is None  # one family: nothing to choose
    with pytest.raises(ValueError, match="'Maybe.' of question 'Is there a car ahead"):
        fit_answer_types(["Is there a car ahead?", "Why is the car acting like this?"],
                         ["exist_car", "cause"], ["exist", "cause"], ["Maybe.", ANSWERS[2]],
                         embed, ANSWERS)
    with pytest.raises(ValueError, match="in families 'exist' and 'cause'"):
        fit_answer_types(["Is there a car ahead?"] * 2, ["exist_car"] * 2, ["exist", "cause"],
                         ["Yes.", ANSWERS[2]], embed, ANSWERS)


def test_a_trained_scene_model_has_answer_types_and_refits_them(scene, scene_model, tmp_path):
    import shutil

    import torch

    from whydrive.cli import app
    from whydrive.vqa.checkpoint import load_checkpoint
    from whydrive.vqa.explainer import Explainer

    _, ds, _ = scene
    _, ckpt = load_checkpoint(scene_model)
    assert ckpt["answer_types"]["n_answers"] == len(ckpt["answers"])
    ex = Explainer(scene_model)
    assert ex.answer_types is not None
    it = next(i for i in read_split(ds, "test") if i.family == "exist")
    frame, prev = load_rgb(ds / it.image), load_rgb(ds / it.prev_image)
    p, _ = ex.answer([frame], ["Is a person on the road ahead?"], [prev])  # held out
    assert ex.answers[int(p[0].argmax())] in ("Yes.", "No.")
    # As a model trained before answer types: `vqa answer-types` gives them back, the same.
    shutil.copytree(scene_model, tmp_path / "m")
    torch.save({k: v for k, v in ckpt.items() if k != "answer_types"},
               tmp_path / "m" / "model.pt")
    assert Explainer(tmp_path / "m").answer_types is None
    r = CliRunner().invoke(app, ["vqa", "answer-types", "--model", str(tmp_path / "m"),
                                 "--data", str(ds)])
    assert r.exit_code == 0, r.output
    res = json.loads(r.stdout.strip().splitlines()[-1])
    _, after = load_checkpoint(tmp_path / "m")
    assert res["old"] is None and res["new"] == after["answer_types"]["calibration"]
    assert after["answer_types"]["allowed"] == ckpt["answer_types"]["allowed"]
    assert res["new"]["tau"] == pytest.approx(ckpt["answer_types"]["tau"])
    assert all(torch.equal(after["state_dict"][k], v) for k, v in ckpt["state_dict"].items())
