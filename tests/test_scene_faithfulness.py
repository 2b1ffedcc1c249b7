"""Faithfulness of scene answers: the replay that re-renders a recorded frame with its cause
taken away (`vqa.counterfactual`) and the summary of what the answers did then
(`vqa.scene_faithfulness`). The command itself is tested with the explainer
(tests/test_scene_explainer.py)."""

from __future__ import annotations

import numpy as np
import pytest

from whydrive.drivelog.reader import DriveLog
from whydrive.vqa.counterfactual import Intervention, replay_interventions


def test_replay_renders_the_logged_frame_and_removes_only_the_actor(scene):
    drives, _, _ = scene
    log = DriveLog(drives[0])
    pick = None
    for rec in log.episodes:
        a = log.actors(rec["episode"])
        seen = a[(a.visible > 0.8) & (a.visible_px > 400)]
        if len(seen):
            pick = seen.iloc[0]
            break
    assert pick is not None, "no well visible actor in the test drives"
    ep, fr, actor = int(pick.episode), int(pick.frame), int(pick.actor)
    iv = Intervention("remove", actor)
    (out,) = list(replay_interventions(drives[0], {ep: {fr: [iv]}}))
    assert out.logged_diff < 3.0  # the replay is the recording, up to JPEG's rounding
    diff = np.abs(out.variants[iv].astype(int) - out.original).sum(2) > 0
    assert diff.any()
    x0, y0, x1, y1 = (int(v) for v in (pick.x0, pick.y0, pick.x1, pick.y1))
    inside = diff[max(0, y0 - 4):y1 + 5, max(0, x0 - 4):x1 + 5].sum()
    assert inside / diff.sum() > 0.95
    with pytest.raises(ValueError, match="no episode 999"):
        list(replay_interventions(drives[0], {999: {0: [iv]}}))
    with pytest.raises(ValueError, match="expected remove or green"):
        Intervention("paint", 1)


def test_a_refusal_is_no_change_of_explanation():
    import pandas as pd

    from whydrive.vqa.scene_faithfulness import answer_changed, summarize_scene

    causes = ["red_light", "red_light", "red_light", "lead_car"]
    # A refusal's None as pandas 3 keeps it beside strings (NaN), and as pandas 2 does.
    for removed in (pd.Series(["none", "red_light", None, "pedestrian"]),
                    pd.Series(["none", "red_light", None, "pedestrian"], dtype=object)):
        assert answer_changed(removed, causes) == [True, False, False, True]
    alone = pd.Series(["red_light", "red_light", None, "lead_car"])
    df = pd.DataFrame({"cause": causes, "pred": causes, "agree": True, "conf": 0.9,
                       "pred_removed": removed, "cause_in_view": True, "replay_diff": 1.0,
                       "changed": answer_changed(removed, causes), "agent_changes": True,
                       "also_removed": [0, 0, 0, 2], "pred_removed_alone": alone,
                       "cause_in_view_alone": True,
                       "changed_alone": answer_changed(alone, causes)})
    cf = summarize_scene(df)["counterfactual"]
    assert cf["causal_faithfulness"] == 0.5 and cf["no_cause_in_view"] == 0.25
    # The lead car's queue removed with it: the whole hazard changed the answer, the car
    # alone did not.
    assert cf["frames_hazard_wider"] == 1 and cf["per_cause"]["lead_car"]["hazard_wider"] == 1
    assert cf["causal_faithfulness_actor_alone"] == 0.0
    assert cf["per_cause"]["lead_car"]["changed_actor_alone"] == 0.0
    # A table from before the whole hazard reads as the actor alone.
    old = summarize_scene(df.drop(columns=["also_removed", "pred_removed_alone",
                                           "cause_in_view_alone", "changed_alone"]))
    assert old["counterfactual"]["causal_faithfulness_actor_alone"] == 0.5
    assert old["counterfactual"]["frames_hazard_wider"] == 0


def test_a_removed_hazard_takes_the_queue_behind_it_and_the_other_pedestrian():
    from whydrive.vqa.counterfactual import _apply, whole_hazard
    from whydrive.world.traffic.actors import ACTOR_KINDS, Actors

    # Ego at the origin heading +x. Rows: the lead car, the car queued behind it, a car in
    # the next lane, a parked car at the kerb, a pedestrian standing in the path and
    # one walking into it, and a car far beyond the lead car's range.
    kinds = ["car", "car", "car", "parked_car", "pedestrian", "pedestrian", "car"]
    xy = [(8, 0), (15, 0.5), (12, -3.6), (10, 2.8), (6, 0.3), (7, 1.5), (300, 0)]
    n = len(kinds)
    actors = Actors(id=np.arange(n), kind=np.array([ACTOR_KINDS.index(k) for k in kinds]),
                    active=np.ones(n, bool), x=np.array([p[0] for p in xy], float),
                    y=np.array([p[1] for p in xy], float), yaw=np.zeros(n),
                    speed=np.zeros(n), length=np.full(n, 4.5), width=np.full(n, 1.8),
                    colour=np.zeros(n, np.int8))
    info = {"x": 0.0, "y": 0.0, "yaw": 0.0, "pedestrian": {"id": 4}, "walker": {"id": 5}}
    lead = Intervention("remove", 0, "lead_car")
    assert whole_hazard(actors, info, lead) == Intervention("remove", 0, "lead_car", (1,))
    walker = Intervention("remove", 5, "pedestrian")
    assert whole_hazard(actors, info, walker).also == (4,)
    assert whole_hazard(actors, {**info, "walker": None}, Intervention(
        "remove", 4, "pedestrian")) == Intervention("remove", 4, "pedestrian")
    light = Intervention("green", 0, "red_light")
    assert whole_hazard(actors, info, light) is light
    after, _ = _apply(whole_hazard(actors, info, lead), actors, ())
    assert after.active.tolist() == [False, False, True, True, True, True, True]
    with pytest.raises(ValueError, match="only a removal"):
        Intervention("green", 0, "red_light", (1,))
