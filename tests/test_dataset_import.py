import csv
import json
import shutil
from pathlib import Path

import pytest
from PIL import Image

from whydrive.dataset.protocols import PAPER_TABLE_I, maneuver_of_answer, questions_for
from whydrive.dataset.vqa_ad import import_vqa_ad, infer_category, normalise_answer
from whydrive.world.maneuver import MANEUVERS, Maneuver

SHARED = Path(__file__).resolve().parents[2] / "shared" / "datasets" / "vqa-ad"
CSV = SHARED / "VQA annotations" / "Autonomous_Driving_Question_Answering_Annotation_Training.csv"
IMAGES = SHARED / "Training Data"
needs_shared = pytest.mark.skipif(not CSV.exists(), reason="../shared/datasets/vqa-ad absent")


@needs_shared
def test_imports_all_250_rows_of_the_authors_training_split(tmp_path):
    card, report = import_vqa_ad(CSV, IMAGES, tmp_path / "ds")
    assert report.rows == 250 and report.imported == 250 and report.rejected == []
    counts = card["counts"]["all"]["carla-town01"]
    assert counts == {m.value: 50 for m in MANEUVERS}
    rows = list(csv.DictReader((tmp_path / "ds" / "all.csv").open()))
    assert len(rows) == 250
    for r in rows[::17]:
        assert (tmp_path / "ds" / r["Path"]).exists()
        assert r["Answer"] == PAPER_TABLE_I[Maneuver(r["Category"])][1]
    assert len({r["Segment"] for r in rows}) == 25  # 5 segments x 5 categories


@needs_shared
def test_import_with_neutral_and_premise_questions(tmp_path):
    _, report = import_vqa_ad(CSV, IMAGES, tmp_path / "n", protocol="neutral", split="train")
    rows = list(csv.DictReader((tmp_path / "n" / "train.csv").open()))
    assert len(rows) == 3 * 250
    assert not any(w in r["Question"].lower() for r in rows for w in ("left", "right"))
    import_vqa_ad(CSV, IMAGES, tmp_path / "p", protocol="premise")
    rows = list(csv.DictReader((tmp_path / "p" / "all.csv").open()))
    assert len(rows) == 5 * 250
    assert sum(r["PremiseTrue"] == "0" for r in rows) == 4 * 250


def test_answers_are_normalised():
    want = "Because the road is clear."
    for raw in ("because the road is clear", "Because the road is clear!",
                "  Because  the road is   clear.  ", "BECAUSE THE ROAD IS CLEAR."):
        assert normalise_answer(raw) == want
    assert normalise_answer("something else") == "Something else."


def test_category_inferred_from_questions():
    assert infer_category("Why is the car turning left at T-junction?") \
        == Maneuver.TURN_LEFT_AT_JUNCTION
    assert infer_category("why is the car turning right at t junction") \
        == Maneuver.TURN_RIGHT_AT_JUNCTION
    assert infer_category("Why is the car turning to the left?") == Maneuver.TURN_LEFT
    assert infer_category("Why is the car going straight?") == Maneuver.GO_STRAIGHT
    assert infer_category("What colour is the sky?") is None


def test_other_sizes_punctuation_and_bad_rows_reported(tmp_path):
    images = tmp_path / "imgs"
    images.mkdir()
    Image.new("RGB", (800, 600), (90, 90, 90)).save(images / "Turn_left_seg1_frame1.png")
    Image.new("RGB", (320, 240), (90, 90, 90)).save(images / "Go_straight_seg2_frame4.jpg")
    rows = [
        ["1", "Why is the car turning to the left?", "Causal",
         "because the road is bending to the left", r"C:\Users\x\Test\Turn_left_seg1_frame1.png"],
        ["2", "Why is the car going straight?", "Causal", "Because the road is clear!",
         "/home/a/Go_straight_seg2_frame4.jpg"],
        ["3", "Why is the car going straight?", "Causal", "Because the road is clear.",
         "/home/a/missing.jpg"],
        ["4", "What is the weather?", "Causal", "Sunny.", "/home/a/Go_straight_seg2_frame4.jpg"],
    ]
    path = tmp_path / "test.csv"
    with path.open("w", newline="", encoding="utf-8-sig") as f:
        w = csv.writer(f)
        w.writerow(["Question_ID", "Question", "Type", "Answer", "Path"])
        w.writerows(rows)
    _, report = import_vqa_ad(path, images, tmp_path / "ds", split="test")
    assert report.imported == 2
    reasons = {r["question_id"]: r["reason"] for r in report.rejected}
    assert "no image named 'missing.jpg'" in reasons["3"]
    assert "cannot infer the action category" in reasons["4"]
    out = list(csv.DictReader((tmp_path / "ds" / "test.csv").open()))
    assert [r["Answer"] for r in out] == ["Because the road is bending to the left.",
                                         "Because the road is clear."]
    assert Image.open(tmp_path / "ds" / out[0]["Path"]).size == (800, 600)


def test_missing_column_is_one_sentence(tmp_path):
    path = tmp_path / "bad.csv"
    path.write_text("Question_ID,Question,Answer\n1,Why?,Because.\n")
    with pytest.raises(ValueError, match="missing column 'Path'"):
        import_vqa_ad(path, tmp_path, tmp_path / "ds")


def test_import_is_byte_reproducible(tmp_path):
    if not CSV.exists():
        pytest.skip("../shared/datasets/vqa-ad absent")
    import_vqa_ad(CSV, IMAGES, tmp_path / "a", protocol="neutral")
    import_vqa_ad(CSV, IMAGES, tmp_path / "b", protocol="neutral")
    for name in ("vqa/all_questions.json", "vqa/all_annotations.json", "answers.json",
                 "all.csv", "meta/info.json"):
        a = (tmp_path / "a" / name).read_bytes()
        b = (tmp_path / "b" / name).read_bytes()
        if name == "meta/info.json":
            a = json.dumps({k: v for k, v in json.loads(a).items() if k != "sources"}).encode()
            b = json.dumps({k: v for k, v in json.loads(b).items() if k != "sources"}).encode()
        assert a == b, name
    shutil.rmtree(tmp_path / "a")


def test_protocol_answers_map_back_to_their_maneuver():
    for m in MANEUVERS:
        for protocol in ("paper", "neutral", "premise"):
            for qa in questions_for(protocol, m, 3):
                assert maneuver_of_answer(qa.answer) == m
