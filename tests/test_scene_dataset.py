"""The scene protocol on real recorded frames: every family's answers follow the drive log."""

from __future__ import annotations

import csv
import filecmp
import json
import re
from collections import Counter

import pytest

from whydrive.dataset.build import BuildConfig, build_dataset
from whydrive.dataset.scene import (
    CAUSE_ANSWER,
    CAUSE_NAMED,
    COUNT_ANSWERS,
    FAMILIES,
    LIGHT_AHEAD_M,
    LONGITUDINAL_PHRASE,
    MANEUVER_PHRASE,
    NONE_AHEAD,
    REFUSAL,
    VISIBLE_MIN,
    VISIBLE_PX_MIN,
    cause_question,
    distance_answer,
    questions,
)
from whydrive.dataset.scene_build import question_only_ceiling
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


def _light_seen(row) -> bool:
    """The ego's light is in range and its head seen whole, tall enough to read."""
    return (row.light_state in ("r", "y", "G") and 0 <= row.stop_line_m <= LIGHT_AHEAD_M[1]
            and row.light_lamps_seen == 3 and row.light_y1 - row.light_y0 >= 8.0)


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
            if row.cause == "red_light":  # pointed at where its head is seen
                assert (r["Box"] != "") == _light_seen(row)
        elif fam == "premise":
            # Answered with the true cause, whichever cause the question names.
            named = next(c for c, name in CAUSE_NAMED.items() if q.endswith(f" {name}?"))
            assert a == CAUSE_ANSWER[row.cause] and r["Cause"] == row.cause
            assert r["PremiseTrue"] == str(int(named == row.cause))
        elif fam == "status":
            if row.light_state in ("r", "y", "G") and 0 <= row.stop_line_m <= \
                    LIGHT_AHEAD_M[1]:
                # Asked only where the head is seen whole, and pointed at.
                assert _light_seen(row)
                colour = {"r": "red", "y": "yellow", "G": "green"}[row.light_state]
                assert a == f"The light is {colour}."
                box = [float(v) for v in r["Box"].split(",")]
                assert box == pytest.approx([row.light_x0, row.light_y0, row.light_x1,
                                             row.light_y1], abs=0.06)
            else:
                assert a == "There is no traffic light ahead." and r["Box"] == ""
                assert row.light_x0 != row.light_x0  # no head of it in the frame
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
            assert a == (distance_answer(row.stop_line_m) if _light_seen(row)
                         else NONE_AHEAD)
        elif fam == "exist" and "light" in q:
            assert a == ("Yes." if _light_seen(row) else "No.")
            assert _light_seen(row) or row.light_x0 != row.light_x0
        elif fam == "distance":
            ahead = vis[(vis.kind == "car") & (vis.y_m.abs() <= 1.75) & (vis.x_m > 0)]
            assert a == (distance_answer(ahead.distance_m.min()) if len(ahead) else NONE_AHEAD)
        elif fam == "counterfactual":
            assert row.longitudinal_action in ("stopped", "stopping")
            if "light" in q or "signal" in q:
                assert _light_seen(row)
                goes = row.effect_red_light > 0.3 or row.cause == "red_light"
                assert a == ("No." if goes else "Yes.")
        elif fam == "unanswerable":
            assert a == REFUSAL
    assert seen == set(FAMILIES)
    # The drives hold frames whose light is in range but not seen (above the frame at its
    # stop line, round a bend): the rule above is not vacuous.
    frames = DriveLog(drives[0]).frames()
    in_range = frames.light_state.isin(["r", "y", "G"]) & frames.stop_line_m.between(0, 50)
    unseen = in_range & ~(frames.light_lamps_seen.eq(3)
                          & (frames.light_y1 - frames.light_y0).ge(8.0))
    assert unseen.sum() > 0 and (in_range & ~unseen).sum() > 0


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


def _graph(lon: str, cause: str, light: dict | None = None, stop_line_m: float = 80.0,
           objects: tuple = ()) -> dict:
    return {"objects": list(objects), "light": light, "maneuver": "go_straight",
            "longitudinal": lon, "cause": cause, "cause_asked": True,
            "cause_actor_id": -1, "stop_line_m": stop_line_m,
            "light_asked": light is not None or not 0 <= stop_line_m < 5.0,
            "exist_light_asked": True, "effects": dict.fromkeys(CAUSE_NAMED, 0.0)}


def test_the_words_of_a_question_do_not_give_its_answer_away():
    """Version 2 of the protocol: why-questions name no action in training (the held-out
    paraphrases do); a premise names any cause, the true one too, and is answered with the
    true cause, each named cause a kind of its own for balancing; the two distance kinds
    share their answers."""
    named = [questions(_graph("stopped", "red_light"), key)["premise"][0] for key in range(5)]
    assert {qa.premise_true for qa in named} == {True, False}
    assert {qa.answer for qa in named} == {CAUSE_ANSWER["red_light"]}
    assert len({qa.sub for qa in named}) == 5
    waiting = questions(_graph("stopped", "red_light"), 0)["cause"][0]
    moving_off = questions(_graph("starting", "red_light"), 0)["cause"][0]
    assert waiting.question == moving_off.question and waiting.sub == moving_off.sub
    held_out = questions(_graph("starting", "red_light"), 0, paraphrase=True)["cause"][0]
    assert held_out.question == cause_question("starting") == "Why is the car moving off?"
    car = {"id": 3, "kind": "car", "where": "ego_lane", "x_m": 12.0, "distance_m": 12.0,
           "box": (0.4, 0.4, 0.6, 0.6)}
    light = {"state": "red", "id": 0, "stop_line_m": 12.0}
    dist = questions(_graph("stopped", "lead_car", light, 12.0, (car,)), 0)["distance"]
    assert [qa.answer for qa in dist] == ["10 to 25 m."] * 2
    assert {qa.sub for qa in dist} == {"dist_car", "dist_line"}
    # The ceiling: each kind answered with its own most common answer.
    assert question_only_ceiling(named) == 1.0
    mixed = named + [questions(_graph("stopped", "lead_car"), k)["premise"][0]
                     for k in range(5)]
    assert question_only_ceiling(mixed) == 0.5


def test_counterfactual_draws_go_on_for_the_causes_that_drop_out():
    """Most red-light frames drop out of the counterfactual set (the light's head above the
    frame): the next round draws again for the causes short of their share, at the rate they
    survived, and hands the share of a cause that cannot fill it to the others."""
    from whydrive.dataset.scene_counterfactual import next_draws, water_fill

    assert water_fill(9, {"a": 100, "b": 100, "c": 100}) == {"a": 3, "b": 3, "c": 3}
    assert water_fill(9, {"a": 1.5, "b": 100, "c": 100}) == {"a": 1, "b": 4, "c": 4}
    cands = {"lead_car": 3000, "pedestrian": 3000, "red_light": 3000}
    none = dict.fromkeys(cands, 0)
    first, target = next_draws(1500, cands, none, none)
    assert first == target == dict.fromkeys(cands, 500)
    # 1 in 5 red lights survived, every other frame did.
    tried = dict.fromkeys(cands, 500)
    kept = {"lead_car": 500, "pedestrian": 500, "red_light": 100}
    again, target = next_draws(1500, cands, tried, kept)
    assert again == {"red_light": 2000} and target == dict.fromkeys(cands, 500)
    # Red lights are running out: what they can still give is their share, the rest goes to
    # the others, which draw again.
    tried = {"lead_car": 500, "pedestrian": 500, "red_light": 2500}
    kept = {"lead_car": 500, "pedestrian": 500, "red_light": 300}
    again, target = next_draws(1500, cands, tried, kept)
    # (0.12 of them survive: 300 kept + 0.12 x 500 untried = 360)
    assert target == {"red_light": 360, "lead_car": 570, "pedestrian": 570}
    assert again == {"red_light": 500, "lead_car": 70, "pedestrian": 70}
    # A cause none of whose frames survived draws no more; a full set draws nothing.
    again, _ = next_draws(1500, cands, tried, {**kept, "red_light": 0})
    assert "red_light" not in again
    assert next_draws(3, cands, tried, dict.fromkeys(cands, 1))[0] == {}


def test_counterfactual_frames_take_the_cause_away_and_ask_again(scene, tmp_path):
    """`--counterfactual N`: training frames whose cause is an actor or a red light come
    again re-rendered without it, answered with the cause the driver's policy gives in that
    world, which is never the removed one. The training split's cause family is balanced
    with them counted in; the rest of the dataset is as without them."""
    import numpy as np
    from PIL import Image

    drives, ds, _ = scene
    out = tmp_path / "cf"
    build_dataset(drives, out, BuildConfig(protocol="scene", size="400", seed=1,
                                           counterfactual=30))
    info = json.loads((out / "meta" / "info.json").read_text())["counterfactual"]
    rows = _rows(out, "train")
    cf = [r for r in rows if "/cf_" in r["Path"]]
    assert len(cf) == info["frames"] > 0
    assert not any("/cf_" in r["Path"] for r in _rows(out, "test"))
    def others(rs, families=("cause",)):
        # (Question ids count the questions before them, cause questions included.)
        return [{k: v for k, v in r.items() if k != "Question_ID"} for r in rs
                if r["Family"] not in families]

    assert others(r for r in rows if "/cf_" not in r["Path"]) == others(_rows(ds, "train"))
    assert others(_rows(out, "test"), ()) == others(_rows(ds, "test"), ())
    # The cause questions of the frames recorded are taken around what the counterfactual
    # frames already answer: the family's answers, both together, as even as the counts
    # allow, and the card counts them together.
    regular = Counter(r["Answer"] for r in rows if r["Family"] == "cause"
                      and "/cf_" not in r["Path"])
    without = Counter(r["Answer"] for r in _rows(ds, "train") if r["Family"] == "cause")
    from_cf = Counter(r["Answer"] for r in cf)
    both = regular + from_cf
    assert sum(regular.values()) == sum(without.values())
    card = json.loads((out / "meta" / "info.json").read_text())["families"]["train"]["cause"]
    assert card["questions"] == sum(both.values())
    assert card["counterfactual_questions"] == len(cf)
    assert max(both.values()) <= max((without + from_cf).values())
    top = from_cf.most_common(1)[0][0]
    assert regular[top] <= without[top]
    kept = {r["Path"]: r for r in rows}
    for r in cf:
        # The actors taken out with the cause's own (its queue) follow it in the name.
        name = re.fullmatch(r"images/(\w+)/cf_d(\d+)_e(\d+)_(\d+)_([a-z_]+?)(\d+)((?:\+\d+)*)"
                            r"\.jpg", r["Path"])
        town, d, ep, fr, removed, target, more = name.groups()
        assert not more or removed in info["hazard_wider"]
        assert r["Family"] == "cause" and r["Answer"] == CAUSE_ANSWER[r["Cause"]]
        original = f"images/{town}/d{d}_e{ep}_{fr}.jpg"
        row, _ = _frame(drives, original)
        assert row.cause == removed and row.cause_actor_id == int(target)
        # Its original is in the dataset too, in the same segment.
        assert kept[original]["Segment"] == r["Segment"]
        if r["Cause"] == "red_light":  # the light was left as it was: its head box holds
            assert (r["Box"] != "") == _light_seen(row)
            if r["Box"]:
                box = [float(v) for v in r["Box"].split(",")]
                assert box == pytest.approx([row.light_x0, row.light_y0, row.light_x1,
                                             row.light_y1], abs=0.06)
        assert (out / r["PrevPath"]).exists() and "/cf_" in r["PrevPath"]
        # The cause is gone from the picture: the frame or its previous frame differs
        # (beyond JPEG noise) from the recorded one.
        diffs = []
        for cf_img, orig in ((r["Path"], original), (r["PrevPath"], kept[original]["PrevPath"])):
            a = np.asarray(Image.open(out / cf_img), dtype=np.int16)
            b = np.asarray(Image.open(out / orig), dtype=np.int16)
            diffs.append(int((np.abs(a - b).max(axis=2) > 60).sum()))
        assert max(diffs) > 0, (r["Path"], diffs)
    assert sum(info["answers"].values()) == len(cf)


def test_nothing_points_at_the_green_light_in_training_only(scene, tmp_path):
    """`nothing_points_at_light`: a training "nothing is in its way" answer (cause or
    premise, counterfactual frames' too) gets the box of the ego's light head where it is
    seen whole and green, or was red and the intervention switched it green; every other
    answer, and the whole test split, is as without it."""
    drives, ds, _ = scene
    out = tmp_path / "at-light"
    build_dataset(drives, out, BuildConfig(protocol="scene", size="400", seed=1,
                                           counterfactual=30, nothing_points_at_light=True))
    def bare(rows):
        return [{k: v for k, v in r.items() if k != "Question_ID"} for r in rows]

    assert bare(_rows(out, "test")) == bare(_rows(ds, "test"))
    nothing = CAUSE_ANSWER["none"]
    boxed = {"real": 0, "counterfactual": 0}
    plain = {r["Path"] + r["Question"]: r for r in _rows(ds, "train")}
    for r in _rows(out, "train"):
        cf = re.fullmatch(r"images/(\w+)/cf_d(\d+)_e(\d+)_(\d+)_([a-z_]+?)\d+(?:\+\d+)*\.jpg",
                          r["Path"])
        original = (f"images/{cf.group(1)}/d{cf.group(2)}_e{cf.group(3)}_{cf.group(4)}.jpg"
                    if cf else r["Path"])
        if r["Answer"] != nothing or r["Family"] not in ("cause", "premise"):
            if not cf and r["Family"] not in ("cause", "premise"):
                assert bare([r]) == bare([plain[r["Path"] + r["Question"]]])
            continue
        row, _ = _frame(drives, original)
        green = _light_seen(row) and (row.light_state == "G"
                                      or (cf is not None and cf.group(5) == "red_light"))
        assert (r["Box"] != "") == green, (r["Path"], r["Family"])
        if green:
            box = [float(v) for v in r["Box"].split(",")]
            assert box == pytest.approx([row.light_x0, row.light_y0, row.light_x1,
                                         row.light_y1], abs=0.06)
            boxed["counterfactual" if cf else "real"] += 1
    assert boxed["real"] > 0 and boxed["counterfactual"] > 0, boxed


def test_training_majority_slack_keeps_more_of_a_family_with_a_rare_answer():
    """A family whose rarest answer has 100 of 3,100 questions: with its majority within 5
    points of even (0.30 of 4 answers) it keeps under 1,000, the rare answer capping the
    rest; with a training slack of 0.15 (0.40) it keeps the 3,000 asked for."""
    import numpy as np

    from whydrive.dataset.scene_build import TEST_MAJORITY_SLACK, _budget, balanced_take

    answers = ["amber"] * 100 + ["red"] * 1000 + ["green"] * 1000 + ["none"] * 1000
    tight = _budget(answers, 3000)
    loose = _budget(answers, 3000, 0.15)
    assert TEST_MAJORITY_SLACK == 0.05
    assert 900 < tight < 1000 and loose == 3000
    for b, slack in ((tight, 0.05), (loose, 0.15)):
        kept = [answers[i] for i in balanced_take(answers, b, np.random.default_rng(0))]
        shares = {a: kept.count(a) / len(kept) for a in set(kept)}
        assert max(shares.values()) <= 0.25 + slack + 1e-9
        assert kept.count("amber") == 100  # every rare answer is kept either way


def test_a_family_is_balanced_around_the_answers_it_already_holds():
    """`balanced_take(prior=...)`: the counterfactual frames' cause questions, mostly
    "nothing", are already in the family; the take then fills the other answers up to them
    first, and takes the prior's answer only once the others reach it."""
    import numpy as np

    from whydrive.dataset.scene_build import balanced_take

    answers = ["none"] * 500 + ["red"] * 500 + ["ped"] * 40
    rng = np.random.default_rng(0)
    kept = Counter(answers[i] for i in balanced_take(answers, 600, rng, Counter(none=300)))
    assert kept == Counter(ped=40, red=430, none=130)  # level 430 over the prior's 300
    kept = Counter(answers[i] for i in balanced_take(answers, 200, rng, Counter(none=300)))
    assert kept == Counter(ped=40, red=160)  # below the prior's level: none of it taken
    # Without a prior it is the plain water-filling.
    kept = Counter(answers[i] for i in balanced_take(answers, 600, rng))
    assert kept == Counter(ped=40, red=280, none=280)
    # The budget is kept exactly, and no candidate twice.
    idx = balanced_take(answers, 601, rng, Counter(none=3, other=1000))
    assert len(idx) == len(set(idx)) == 601


def test_counted_in_the_counterfactual_answers_cannot_stay_the_majority():
    """`_budget_over`: 3,000 counterfactual "nothing" answers over real candidates of four
    causes (3,000 each, 1,000 pedestrians) and "nothing" (3,000). Sized from the real
    answers alone (`_budget`) the family takes them all and "nothing" ends at 6,000 of
    16,000 (0.375 of 5 answers); counted in, it takes the other causes and no real
    "nothing", and the family is within the slack of even. Where the prior alone tips the
    family, the budget is the one that leaves it most even."""
    import numpy as np

    from whydrive.dataset.scene_build import _budget, _budget_over, balanced_take

    answers = (["red"] * 3000 + ["lead"] * 3000 + ["curve"] * 3000 + ["ped"] * 1000
               + ["nothing"] * 3000)
    prior = Counter(nothing=3000)

    def family(b: int) -> Counter:
        kept = Counter(answers[i] for i in balanced_take(answers, b, np.random.default_rng(0),
                                                         prior))
        return kept + prior

    plain = family(_budget(answers, 20000))
    assert plain["nothing"] / sum(plain.values()) > 0.35
    b = _budget_over(answers, 20000, prior)
    fam = family(b)
    assert max(fam.values()) / sum(fam.values()) <= 0.2 + 0.05 + 1e-9
    assert fam["red"] == fam["lead"] == fam["curve"] == 3000 and fam["ped"] == 1000
    # Few real candidates: 400 of each cause cannot even out 3,000 "nothing"; the budget
    # then takes every other cause and no real "nothing" (the least uneven family).
    few = ["red"] * 400 + ["lead"] * 400 + ["nothing"] * 400
    b = _budget_over(few, 5000, prior)
    kept = Counter(few[i] for i in balanced_take(few, b, np.random.default_rng(0), prior))
    assert kept == Counter(red=400, lead=400)


def test_the_dashboard_suggests_the_colour_question_where_the_head_is_seen():
    """`serve.questions.light_ahead`: with the frame's light box, only where the dataset
    would ask the colour (head seen whole, 8 px tall); without one, 5-50 m as before."""
    from whydrive.serve.questions import LIGHT_QUESTION, suggestions

    def info(**kw):
        return {"light_state": "r", "stop_line_m": 20.0, "longitudinal_action": "stopping",
                **kw}

    seen = dict(light_x0=400.0, light_y0=120.0, light_x1=410.0, light_y1=150.0,
                light_lamps_seen=3)
    assert LIGHT_QUESTION in suggestions(True, info(**seen))
    assert LIGHT_QUESTION not in suggestions(True, info(**{**seen, "light_lamps_seen": 2}))
    assert LIGHT_QUESTION not in suggestions(True, info(**{**seen, "light_y1": 125.0}))
    out = dict.fromkeys(("light_x0", "light_y0", "light_x1", "light_y1"), float("nan"))
    assert LIGHT_QUESTION not in suggestions(True, info(**out, light_lamps_seen=0))
    assert LIGHT_QUESTION in suggestions(True, info(**seen, stop_line_m=3.0))
    assert LIGHT_QUESTION in suggestions(True, info())  # no light box: the old rule
    assert LIGHT_QUESTION not in suggestions(True, info(stop_line_m=3.0))


def test_traffic_drives_record_the_causes_definition_and_resume_only_under_it(scene, tmp_path):
    import shutil

    from whydrive.agent.causes import CAUSES_VERSION
    from whydrive.drivelog.writer import INFO_PATH, DriveLogWriter

    drives, _, _ = scene
    info = DriveLog(drives[0]).info
    assert info["causes_version"] == CAUSES_VERSION
    # A log of the earlier definition (no field) is not resumed under this one.
    old = tmp_path / "old"
    shutil.copytree(drives[0] / "meta", old / "meta")
    (old / INFO_PATH).write_text(json.dumps({k: v for k, v in info.items()
                                             if k != "causes_version"}))
    mine = {k: v for k, v in info.items() if k not in ("format", "version")}
    with pytest.raises(ValueError, match="field 'causes_version' differs"):
        DriveLogWriter.create(old, mine)
    DriveLogWriter.create(drives[0], mine)  # its own info: resumes
