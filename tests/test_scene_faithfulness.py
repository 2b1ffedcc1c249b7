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


class _Still:
    """Traffic that stands where a test puts it: the actors and no lights or crossings."""

    crossings = ()

    def __init__(self, actors) -> None:
        self._actors = actors

    def actors(self):
        return self._actors

    def lights(self):
        return ()


def test_a_removed_hazard_takes_its_queue_round_the_bend_and_every_pedestrian_in_the_path():
    from whydrive.env.hazards import RouteHazards
    from whydrive.vqa.counterfactual import _apply, whole_hazard
    from whydrive.world.route import Route
    from whydrive.world.town import Town
    from whydrive.world.traffic.actors import ACTOR_KINDS, Actors

    town = Town.named("town01")
    lanes = [town.lane_by_id[k] for k in ("r0f0-r0f1", "r0f1-r0f2", "r0f2-r0f3")]
    assert type(lanes[1].piece).__name__ == "Arc"
    route = Route(town, lanes, 0.0, sum(ln.length for ln in lanes) - 1)
    # Placed along the route (metres along it, metres left of it). Rows: the lead car,
    # the car queued behind it in the bend (4.4 m off the straight line ahead, where a
    # corridor along the ego's heading would miss it), an oncoming car in the other
    # lane, a parked car at the kerb beyond the queue, two pedestrians standing in the
    # path 0.8 m apart (one group: the observation holds one of them) and one on the
    # pavement.
    kinds = ["car", "car", "car", "parked_car", "pedestrian", "pedestrian", "pedestrian"]
    place = [(18, 0.0), (44, 0.0), (14, 3.5), (70, -2.6), (9, 0.4), (9.8, -0.5), (12, -6.0)]
    back = [False, False, True, False, False, False, False]
    j = [int(np.searchsorted(route.s, s)) for s, _ in place]
    h = route.heading[j]
    x = route.x[j] - np.sin(h) * [lat for _, lat in place]
    y = route.y[j] + np.cos(h) * [lat for _, lat in place]
    n = len(kinds)
    actors = Actors(id=np.arange(n), kind=np.array([ACTOR_KINDS.index(k) for k in kinds]),
                    active=np.ones(n, bool), x=x, y=y, yaw=h + np.pi * np.array(back),
                    speed=np.zeros(n), length=np.array([4.5] * 4 + [0.5] * 3),
                    width=np.array([1.8] * 4 + [0.5] * 3), colour=np.zeros(n, np.int8))
    h0 = route.heading[0]
    off = -np.sin(h0) * (x[1] - route.x[0]) + np.cos(h0) * (y[1] - route.y[0])
    assert off > 4.0  # off the line ahead: the bend
    hz = RouteHazards(route, _Still(actors), 30 / 3.6, 0.0)
    hz.read(float(route.x[0]), float(route.y[0]), float(route.heading[0]))
    hz.features(0, 0.0, np.empty(23, np.float32))
    assert hz.lead["id"] == 0 and hz.pedestrian["id"] in (4, 5) and hz.walker is None
    lead = Intervention("remove", 0, "lead_car")
    assert whole_hazard(hz, 0, 0.0, lead) == Intervention("remove", 0, "lead_car", (1,))
    # Asking again leaves what the env's last step found as it was.
    assert hz.lead["id"] == 0 and hz._actors is actors
    first = hz.pedestrian["id"]
    other = 9 - first
    ped = whole_hazard(hz, 0, 0.0, Intervention("remove", first, "pedestrian"))
    assert ped == Intervention("remove", first, "pedestrian", (other,))
    assert whole_hazard(hz, 0, 0.0, Intervention("remove", 3, "parked_car")).also == ()
    light = Intervention("green", 0, "red_light")
    assert whole_hazard(hz, 0, 0.0, light) is light
    after, _ = _apply(whole_hazard(hz, 0, 0.0, lead), actors, ())
    assert after.active.tolist() == [False, False, True, True, True, True, True]
    with pytest.raises(ValueError, match="only a removal"):
        Intervention("green", 0, "red_light", (1,))


def test_light_answers_by_size_bins_status_and_red_light_cause_answers_by_head_height():
    """benchmarks/light_answers_by_size.py reads an evaluate report's predictions: a 12 px
    red head read as green, an 18 px one read right, and a red-light cause question on an
    18 px head answered "nothing" land in their bins with those shares."""
    import importlib.util
    from pathlib import Path

    import pandas as pd

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "light_answers_by_size.py"
    spec = importlib.util.spec_from_file_location("light_answers_by_size", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    red, green = "The light is red.", "The light is green."
    pred = pd.DataFrame([
        {"family": "status", "answer": red, "predicted": green, "correct": 0, "cause": None,
         "box": "10,100,14,112"},
        {"family": "status", "answer": red, "predicted": red, "correct": 1, "cause": None,
         "box": "10,100,16,118"},
        {"family": "cause", "answer": "Because the traffic light is red.",
         "predicted": "Because nothing is in its way.", "correct": 0, "cause": "red_light",
         "predicted_cause": "none", "box": "10,100,16,118"},
        {"family": "exist", "answer": "Yes.", "predicted": "Yes.", "correct": 1,
         "cause": None, "box": None},
    ])
    out = mod.light_answers(pred)
    status = {(r["from_px"], r["to_px"]): r for r in out["status"]["by_head_px"]}
    assert status[(10, 15)]["accuracy"] == 0.0
    assert status[(10, 15)]["per_colour"]["red"]["answered"] == {"green": 1}
    assert status[(15, 20)]["accuracy"] == 1.0
    (cause,) = out["cause_red_light"]["by_head_px"]
    assert (cause["from_px"], cause["questions"], cause["answered_nothing"]) == (15, 1, 1.0)
