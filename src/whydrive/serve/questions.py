"""What the dashboard asks and suggests, and what it records about a scene answer.

A maneuver model is asked "Why is the car doing this?" whenever the maneuver changes. A
scene model is asked about the car's action when its longitudinal action changes too: the
cause question ("Why is the car stopping?") when the new action needs a reason, else "What
is the car doing?". Suggested questions follow the scene: a light ahead suggests its
colour, stopping suggests why, a pedestrian or a car in view suggests asking about them.
"""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

from whydrive.dataset.scene import (
    LIGHT_AHEAD_M,
    WHY_VERB,
    T,
    cause_question,
    light_view,
    template_of,
)
from whydrive.vqa.grounding import Evidence, iou
from whydrive.vqa.scene_eval import cause_of_answer

MANEUVER_AUTO = "Why is the car doing this?"
MANEUVER_SUGGESTED = ("Why is the car doing this?", "What is the car doing?",
                      "What is the road ahead like?")
SCENE_ACTION = T["action"][0][0]
LIGHT_QUESTION = "What colour is the light?"
PEDESTRIAN_QUESTION = T["exist_ped"][0][0]
CAR_QUESTION = T["exist_car"][0][0]
COUNT_QUESTION = T["count_car"][0][0]
OBJECT_P_MIN = 0.5
"""A box is drawn and logged when the model gives at least this probability to the answer
being about an object in view."""
ACTOR_IOU_MIN = 0.1
"""The evidence box names the actor in view it overlaps most, if at least this much."""

_FAMILY_OF_KEY = {"action": "action", "cause": "cause", "exist_ped": "exist",
                  "exist_car": "exist", "exist_light": "exist", "count_car": "count",
                  "count_ped": "count", "status": "status", "dist_car": "distance",
                  "dist_line": "distance", "cf_light": "counterfactual",
                  "cf_ped": "counterfactual", "premise": "premise",
                  "unanswerable": "unanswerable"}
_FAMILY_OF_TEMPLATE = {t: _FAMILY_OF_KEY[k] for k, (a, b) in T.items() for t in (*a, *b)}


def auto_question(scene: bool, info: dict[str, Any]) -> str:
    if not scene:
        return MANEUVER_AUTO
    lon = info.get("longitudinal_action")
    return cause_question(lon) if lon in WHY_VERB else SCENE_ACTION


def light_ahead(info: dict[str, Any]) -> bool:
    """The ego's light is ahead and, where the frame's light box is known, its head seen
    whole: the colour question is suggested where the dataset would ask it."""
    view = light_view(SimpleNamespace(**info)) if "light_lamps_seen" in info else None
    near = LIGHT_AHEAD_M[0] if view is None else 0.0
    return info.get("light_state") in ("G", "y", "r") and \
        near <= float(info.get("stop_line_m", -1.0)) <= LIGHT_AHEAD_M[1] and \
        (view is None or view["seen"])


def suggestions(scene: bool, info: dict[str, Any] | None) -> list[str]:
    if not scene:
        return list(MANEUVER_SUGGESTED)
    out = [SCENE_ACTION]
    info = info or {}
    lon = info.get("longitudinal_action")
    if lon in WHY_VERB:
        out.insert(0, cause_question(lon))
    if light_ahead(info):
        out.append(LIGHT_QUESTION)
    kinds = {a["kind"] for a in info.get("visible_actors", [])}
    if "pedestrian" in kinds:
        out.append(PEDESTRIAN_QUESTION)
    if kinds & {"car", "parked_car"}:
        out += [CAR_QUESTION, COUNT_QUESTION]
    return out


def family_of(question: str) -> str | None:
    """The question's family, where it is one of the scene protocol's templates."""
    return _FAMILY_OF_TEMPLATE.get(template_of(question))


def scene_fields(question: str, answer: str, evidence: Evidence | None,
                 info: dict[str, Any]) -> dict[str, Any]:
    """A scene answer's part of its forensic record: the question's family, the cause the
    answer names, the box of the object it is about (frame pixels) and which actor in view
    that is (-1: none or not an actor), and the cause the drive found for the car's action
    then (by intervention on the driver's policy)."""
    box, actor, p_obj = None, -1, None
    if evidence is not None:
        p_obj = round(evidence.p_object, 4)
        if evidence.p_object >= OBJECT_P_MIN:
            box = [round(v, 1) for v in evidence.box]
            best = max(info.get("visible_actors", []), default=None,
                       key=lambda a: iou(evidence.box, a["box"]))
            if best is not None and iou(evidence.box, best["box"]) >= ACTOR_IOU_MIN:
                actor = int(best["id"])
    return {"family": family_of(question), "cause": cause_of_answer(answer),
            "actor_id": actor, "box": box, "p_object": p_obj,
            "point": [round(v, 1) for v in evidence.point] if box is not None else None,
            "logged_cause": info.get("cause"),
            "longitudinal_action": info.get("longitudinal_action")}
