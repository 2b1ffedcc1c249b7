"""The scene protocol on real recorded frames: every family's answers follow the drive log."""

from __future__ import annotations

import csv
import filecmp
import re

import pytest

from whydrive.dataset.build import BuildConfig, build_dataset
from whydrive.dataset.scene import (
    CAUSE_ANSWER,
    COUNT_ANSWERS,
    FAMILIES,
    LIGHT_AHEAD_M,
    LONGITUDINAL_PHRASE,
    MANEUVER_PHRASE,
    REFUSAL,
    VISIBLE_MIN,
    VISIBLE_PX_MIN,
    dist_bin,
)
from whydrive.drivelog.reader import DriveLog
from whydrive.drivelog.record import DriveConfig, record_drives

NAME = re.compile(r"images/(\w+)/d(\d+)_e(\d+)_(\d+)\.jpg")


def _rows(ds, split):
    with (ds / f"{split}.csv").open() as f:
        return list(csv.DictReader(f))


def _frame(drives, path):
    town, d, ep, fr = NAME.fullmatch(path).groups()
    log = DriveLog(drives[int(d)])
    row = log.table(int(ep)).set_index("frame").loc[int(fr)]
    actors = log.actors(int(ep))
    return row, actors[actors.frame == int(fr)]


def test_every_family_answers_what_the_log_says(scene):
    drives, ds, _ = scene
    rows = _rows(ds, "train") + _rows(ds, "test")
    seen = set()
    for r in rows:
        fam = r["Family"]
        seen.add(fam)
        row, actors = _frame(drives, r["Path"])
        vis = actors[(actors.visible >= VISIBLE_MIN) & (actors.visible_px >= VISIBLE_PX_MIN)]
        q, a = r["Question"], r["Answer"]
        if fam == "action":
            assert a == (f"The car is {LONGITUDINAL_PHRASE[row.longitudinal_action]} "
                         f"{MANEUVER_PHRASE[row.maneuver]}.")
        elif fam == "cause":
            assert row.cause_asked and a == CAUSE_ANSWER[row.cause] and r["Cause"] == row.cause
            if r["Actor_ID"]:
                assert int(r["Actor_ID"]) == row.cause_actor_id
        elif fam == "premise":
            assert a.startswith("Not for ") and a.endswith(
                CAUSE_ANSWER[row.cause][1:]) and r["PremiseTrue"] == "0"
        elif fam == "status":
            if LIGHT_AHEAD_M[0] <= row.stop_line_m <= LIGHT_AHEAD_M[1]:
                colour = {"r": "red", "y": "yellow", "G": "green"}[row.light_state]
                assert a == f"The light is {colour}."
            else:
                assert a == "There is no traffic light ahead."
        elif fam == "count":
            kinds = ("pedestrian",) if "pedestrian" in q or "people" in q else (
                "car", "parked_car")
            n = int(vis.kind.isin(kinds).sum())
            assert a == COUNT_ANSWERS[min(n, 3)] + "."
        elif fam == "exist" and ("pedestrian" in q or "walking" in q or "person" in q):
            crossing = vis[(vis.kind == "pedestrian") & vis.y_m.between(-1.75, 5.25)]
            assert a == ("Yes." if len(crossing) else "No.")
        elif fam == "exist" and "car" in q:
            ahead = vis[(vis.kind == "car") & (vis.y_m.abs() <= 1.75) & (vis.x_m > 0)]
            assert a == ("Yes." if len(ahead) else "No.")
            if len(ahead):
                box = [float(v) for v in r["Box"].split(",")]
                near = ahead.sort_values("distance_m").iloc[0]
                assert box == pytest.approx([near.x0, near.y0, near.x1, near.y1], abs=0.06)
        elif fam == "distance" and "stop line" in q:
            assert a == (f"The stop line is {dist_bin(row.stop_line_m)} away."
                         if LIGHT_AHEAD_M[0] <= row.stop_line_m <= LIGHT_AHEAD_M[1]
                         else "There is no stop line ahead.")
        elif fam == "counterfactual":
            assert row.longitudinal_action in ("stopped", "stopping")
            if "light" in q or "signal" in q:
                goes = row.effect_red_light > 0.3 or row.cause == "red_light"
                assert a == ("No." if goes else "Yes.")
        elif fam == "unanswerable":
            assert a == REFUSAL
    assert seen == set(FAMILIES)


def test_balance_and_files(scene):
    _, ds, card = scene
    header = next(csv.reader((ds / "train.csv").open()))
    assert header[-4:] == ["Family", "Cause", "Actor_ID", "Box"]
    for split in ("train", "test"):
        for fam, st in card["families"][split].items():
            # Families whose kinds share one answer set (yes/no; 0-3): the family is as even
            # as each of its kinds.
            if st.get("answers", 0) > 1 and fam in ("exist", "count"):
                assert st["majority_share"] <= st["uniform_share"] + 0.1, (split, fam, st)
    para = _rows(ds, "test_paraphrase")
    test = _rows(ds, "test")
    assert [r["Answer"] for r in para] == [r["Answer"] for r in test]
    assert sum(p["Question"] != t["Question"] for p, t in zip(para, test, strict=True)) > \
        0.5 * len(test)
    assert "entropy (bits)" in (ds / "card.md").read_text()


def test_same_drives_same_bytes_and_static_drives_refused(scene, tmp_path):
    drives, ds, _ = scene
    again = tmp_path / "again"
    build_dataset(drives, again, BuildConfig(protocol="scene", size="400", seed=1))
    for name in ("train.csv", "test.csv", "test_paraphrase.csv", "answers.json", "vocab.json",
                 "card.json", "vqa/train_questions.json", "vqa/test_annotations.json"):
        assert filecmp.cmp(ds / name, again / name, shallow=False), name
    static = tmp_path / "static"
    record_drives(DriveConfig(town="town01", driver="expert", routes=1, seed=2, fps=5,
                              frames="jpeg", route_max_m=300.0), static, progress=False)
    with pytest.raises(ValueError, match="recorded without traffic; the scene protocol needs"):
        build_dataset([static], tmp_path / "x", BuildConfig(protocol="scene", size="50"))
    with pytest.raises(ValueError, match="scene protocol has no paper split"):
        build_dataset(drives, tmp_path / "y", BuildConfig(protocol="scene", size="paper"))
