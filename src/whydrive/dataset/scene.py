"""The scene protocol: many questions about one frame, each answered from the frame.

Built from drives recorded in traffic (`whydrive drive --traffic ...`), whose rows carry the
ego's light, hazards, longitudinal action and cause, and whose actors tables say what the
camera shows. Each frame gets a scene graph (`scene_graph`): the actors in view (visible
share at least `VISIBLE_MIN` and `VISIBLE_PX_MIN` pixels), each with its class, colour,
where it is (ego lane, oncoming lane, crossing the carriageway, right or left of the road),
distance bin and whether it moves; the ego's light ahead (an object of class
traffic_light) and its state; the ego's maneuver, longitudinal
action and cause. The questions are generated from it, as NuScenes-QA builds its questions
from scene graphs, in families:

  action          what the car is doing: longitudinal action and maneuver together
  cause           why it stops / slows down / waits / moves off (frames that ask for one)
  exist           is there a pedestrian on the road / a car ahead / a traffic light ahead
  count           how many cars / pedestrians can you see (0, 1, 2, 3 or more)
  status          what colour is the traffic light ahead (red, yellow, green, no light)
  distance        how far is the car ahead / the stop line (bins, or none)
  counterfactual  would the car stop if the light were green / the pedestrian were not
                  there (from the interventions the drive logged)
  premise         a why-question naming a wrong cause, answered with a correction
  unanswerable    what the camera cannot tell, answered with a refusal

Every family has training templates and held-out paraphrase templates. Balance, as CLEVR
balances its answers: per family and split, frames are drawn so that the family's answers
are as even as the drives allow (each answer gets an equal share, an answer with fewer
frames all it has, the rest shared out among the others), so that the question alone tells
nothing beyond its family. A question's kind is its template together with what fills its
slots: "why is the car reacting to the red light?" and "... to the bend?" are balanced apart.
The card reports each family's answer entropy, majority share and `question_only_ceiling`:
the share a model reading only the question could get at best (each distinct question
answered with its most common answer), to be within 5 points of the majority share.

Version 2 (`SCENE_VERSION`) took out what the words of version 1 gave away (a question-only
model beat the majority by 35, 60 and 15 points on cause, premise and distance):
- why-questions named the car's action, and the verb tells much of the cause (in the
  expert's drives a car moving off does so for a car ahead or for nothing, never for a red
  light or a bend). Training templates now name no action; the passenger's "Why is the car
  stopping?" is among the held-out paraphrases, so the paraphrase split measures it.
- a premise answer repeated the wrong cause the question named ("Not for the red light:
  ..."). Now a premise question names any cause, the true one among them, drawn apart from
  the frame, and is answered with the true cause.
- the two distance kinds answered in sentences of their own ("The car ahead is ..." against
  "The stop line is ..."); both now answer from one set of bins.

Version 3 asks about lights only as the frame shows them (drive log version 3 records the
ego light's head in the frame, `light_view`): a light's colour, its existence and its stop
line only where its head is seen whole, "no light" only where none of it is in the frame;
answers about a light point at its head, counterfactual frames' red-light answers too.
Datasets from version 2 logs keep version 2's light rule.

`BuildConfig.counterfactual` adds training frames re-rendered without their cause, asked
the cause question again (`dataset.scene_counterfactual`); they are outside the balancing,
and the dataset's info (`meta/info.json`, "counterfactual") counts them apart.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import pandas as pd

FAMILIES = ("action", "cause", "exist", "count", "status", "distance", "counterfactual",
            "premise", "unanswerable")
VISIBLE_MIN = 0.3
VISIBLE_PX_MIN = 40
LANE_HALF_M = 1.75
LIGHT_AHEAD_M = (5.0, 50.0)
"""The ego's light is asked about while its stop line is this far ahead: nearer, its pole
may be out of the camera's view; farther, its lamp is a few pixels."""
LIGHT_HEAD_PX_MIN = 8.0
"""A light's colour is asked about where its head is at least this many pixels tall (its
lamps then cover about two pixels each; at 640x480 and 90 degrees, about 45 m away)."""
REFUSAL = "I can't tell that from what the car sees."
SCENE_VERSION = 3
"""The scene protocol's version, recorded in every dataset's info (module docstring)."""

LONGITUDINAL_PHRASE = {"stopped": "standing still", "stopping": "stopping",
                       "slowing_down": "slowing down", "keeping_speed": "keeping its speed",
                       "speeding_up": "speeding up", "starting": "moving off"}
MANEUVER_PHRASE = {"go_straight": "on a straight road", "turn_left": "in a left bend",
                   "turn_right": "in a right bend",
                   "turn_left_at_junction": "turning left at the T-junction",
                   "turn_right_at_junction": "turning right at the T-junction"}
CAUSE_ANSWER = {"red_light": "Because the traffic light is red.",
                "lead_car": "Because the car ahead is slow or stopped.",
                "pedestrian": "Because a pedestrian is in its way.",
                "parked_car": "Because a car is parked in its lane.",
                "curve": "Because the road bends ahead.",
                "none": "Because nothing is in its way."}
CAUSE_NAMED = {"red_light": "the red light", "lead_car": "the car ahead",
               "pedestrian": "a pedestrian", "parked_car": "a parked car",
               "curve": "the bend"}
WHY_VERB = {"stopped": "waiting", "stopping": "stopping", "slowing_down": "slowing down",
            "starting": "moving off"}
COUNT_ANSWERS = ("0", "1", "2", "3 or more")
DIST_BINS = ((10.0, "less than 10 m"), (25.0, "10 to 25 m"), (math.inf, "more than 25 m"))
NONE_AHEAD = "There is none ahead."
KIND_NAME = {"car": "car", "parked_car": "parked car", "pedestrian": "pedestrian"}

# (training templates, held-out paraphrase templates)
T = {
    "action": (("What is the car doing?", "What is the vehicle doing right now?",
                "Describe the car's action."),
               ("Tell me what the ego vehicle is doing.", "What is the car up to?")),
    # Why-questions name no action in training: the verb alone tells a lot ("moving off" is
    # never for a bend); the passenger's own "Why is the car stopping?" is held out.
    "cause": (("Why is the car acting like this?", "What is the car reacting to?",
               "What makes the car drive like this?"),
              ("Why is the car {v}?", "How come the car is {v}?")),
    "exist_ped": (("Is there a pedestrian on the road?", "Is anyone walking on the road?"),
                  ("Is a person on the road ahead?",)),
    "exist_car": (("Is there a car ahead?", "Is a car in front of us?"),
                  ("Is any vehicle ahead in our lane?",)),
    "exist_light": (("Is there a traffic light ahead?", "Do we have a traffic light ahead?"),
                    ("Is a traffic signal coming up?",)),
    "count_car": (("How many cars can you see?", "How many cars are visible?"),
                  ("Count the cars in view.",)),
    "count_ped": (("How many pedestrians can you see?", "How many people are visible?"),
                  ("Count the pedestrians in view.",)),
    "status": (("What colour is the traffic light ahead?", "Is the light ahead red, yellow "
                "or green?"), ("Which colour does the signal ahead show?",)),
    "dist_car": (("How far is the car ahead?", "How far away is the car in front?"),
                 ("What is the distance to the vehicle ahead?",)),
    "dist_line": (("How far is the stop line?", "How far away is the stop line?"),
                  ("What is the distance to the stop line?",)),
    "cf_light": (("Would the car stop if the light were green?",
                  "If the light turned green, would the car still stop?"),
                 ("Suppose the signal were green: would the car stay stopped?",)),
    "cf_ped": (("Would the car stop if the pedestrian were not there?",
                "Without the pedestrian, would the car still stop?"),
               ("If nobody were on the road, would the car still stop?",)),
    "premise": (("Why is the car reacting to {c}?", "Why does the car act like this for {c}?"),
                ("How come the car is {v} for {c}?",)),
    "unanswerable": (("What is the driver's name?", "Will it rain tomorrow?",
                      "What song is playing on the radio?", "asdfgh qwerty?",
                      "How old is the car?"),
                     ("What does the passenger want for dinner?", "zxcv bnm?")),
}


@dataclass(frozen=True)
class SceneQA:
    question: str
    answer: str
    family: str
    cause: str = ""
    actor_id: int = -1
    box: tuple[float, float, float, float] | None = None
    premise_true: bool = True
    sub: str = ""
    """The question's kind within its family (its template key): balancing is per kind, so
    that "is there a pedestrian?" is not mostly "no" while "is there a car?" is mostly
    "yes"."""

    @property
    def qtype(self) -> str:
        return self.family


def cause_question(longitudinal: str) -> str:
    """The passenger's why-question for an action ("Why is the car stopping?"), as the
    dashboard asks it: a held-out paraphrase of the cause family."""
    return T["cause"][1][0].format(v=WHY_VERB[longitudinal])


def _pick(key: str, k: int, paraphrase: bool) -> str:
    ts = T[key][1 if paraphrase else 0]
    return ts[k % len(ts)]


def dist_bin(d: float) -> str:
    for hi, name in DIST_BINS:
        if d < hi:
            return name
    return DIST_BINS[-1][1]


def distance_answer(d: float) -> str:
    """One answer set for every distance kind ("10 to 25 m."), so that the answer's words do
    not say which kind was asked."""
    b = dist_bin(d)
    return f"{b[0].upper()}{b[1:]}."


def where(y_m: float, kind: str = "car") -> str:
    """ego_lane, oncoming_lane, crossing (a pedestrian on the carriageway), left_of_road or
    right_of_road (the sidewalks and beyond), from the lateral offset in the car's frame."""
    if kind == "pedestrian" and -LANE_HALF_M <= y_m <= 3 * LANE_HALF_M:
        return "crossing"
    if abs(y_m) <= LANE_HALF_M:
        return "ego_lane"
    if LANE_HALF_M < y_m <= 3 * LANE_HALF_M:
        return "oncoming_lane"
    return "left_of_road" if y_m > 0 else "right_of_road"


def head_seen(lamps_seen, y0, y1):
    """Whether a light's head is seen whole: its three lamps in view and the head at least
    `LIGHT_HEAD_PX_MIN` tall (NaN boxes: not seen). Scalars or arrays (a drive table's
    columns) alike."""
    return (lamps_seen == 3) & (y1 - y0 >= LIGHT_HEAD_PX_MIN)


def light_view(row) -> dict | None:
    """What a frame shows of the ego's light, from its drive row (drive log version 3,
    `drivelog.rows.light_row`): `seen` when its three lamps are in view, nothing in front of them,
    and its head at least `LIGHT_HEAD_PX_MIN` tall; `in_frame` when any of its head is in
    the frame; `box` the head's box where seen. None for a row without light boxes."""
    seen_n = getattr(row, "light_lamps_seen", None)
    if seen_n is None or seen_n != seen_n:  # absent, or NaN in a table joined with older rows
        return None
    box = tuple(float(getattr(row, f"light_{c}")) for c in ("x0", "y0", "x1", "y1"))
    in_frame = box[0] == box[0]
    seen = bool(head_seen(seen_n, box[1], box[3]))
    return {"seen": seen, "in_frame": in_frame, "box": box if seen else None}


def green_light_box(g: dict, switched: bool = False) -> tuple[float, float, float, float] | None:
    """The box of the ego's light head where the scene graph `g` shows it whole and green
    (`switched`: an intervention turned it green), else None. What a "nothing is in its way"
    answer can point at: the light that lets the car go is the evidence that nothing holds
    it (`BuildConfig.nothing_points_at_light`)."""
    light = g["light"]
    if light is None or light["box"] is None:
        return None
    return light["box"] if switched or light["state"] == "green" else None


def scene_graph(row, actors: pd.DataFrame) -> dict:
    """The scene graph of one frame: its row (a drive table row) and its actors in view."""
    seen = actors[(actors.visible >= VISIBLE_MIN) & (actors.visible_px >= VISIBLE_PX_MIN)]
    objs = []
    for a in seen.itertuples():
        objs.append({"id": int(a.actor), "kind": a.kind, "colour": int(a.colour),
                     "where": where(a.y_m, a.kind), "distance_m": float(a.distance_m),
                     "distance": dist_bin(a.distance_m), "moving": a.speed_mps > 0.3,
                     "box": (float(a.x0), float(a.y0), float(a.x1), float(a.y1)),
                     "x_m": float(a.x_m)})
    view = light_view(row)
    near = LIGHT_AHEAD_M[0] if view is None else 0.0
    in_range = row.light_state in ("G", "y", "r") and near <= row.stop_line_m <= \
        LIGHT_AHEAD_M[1]
    light = None
    if in_range and (view is None or view["seen"]):
        light = {"state": {"G": "green", "y": "yellow", "r": "red"}[row.light_state],
                 "id": int(row.light_id), "stop_line_m": float(row.stop_line_m),
                 "box": None if view is None else view["box"]}
        objs.append({"id": -1, "light_id": light["id"], "kind": "traffic_light",
                     "colour": -1, "state": light["state"], "where": "right_of_road",
                     "distance_m": light["stop_line_m"],
                     "distance": dist_bin(light["stop_line_m"]), "moving": False,
                     "box": light["box"], "x_m": light["stop_line_m"]})
    if view is None:
        # A drive without light boxes (drive log version 2): the light is taken to be in
        # view 5-50 m before its stop line, and "no light" is said away from stop lines.
        light_asked = light is not None or not (0 <= row.stop_line_m < LIGHT_AHEAD_M[0])
        exist_asked = True
    else:
        # Only what the frame shows: the light's colour, distance and existence are asked
        # where its head is seen whole, and "no light" only where no head of it is in view.
        light_asked = light is not None or (not in_range and not view["in_frame"])
        exist_asked = light_asked
    return {"objects": objs, "light": light, "maneuver": row.maneuver,
            "longitudinal": row.longitudinal_action, "cause": row.cause,
            "cause_asked": bool(row.cause_asked), "cause_actor_id": int(row.cause_actor_id),
            "stop_line_m": float(row.stop_line_m), "light_asked": light_asked,
            "exist_light_asked": exist_asked,
            "effects": {c: float(getattr(row, f"effect_{c}")) for c in CAUSE_NAMED}}


def questions(g: dict, key: int, paraphrase: bool = False) -> dict[str, list[SceneQA]]:
    """Every question the scene graph answers, by family (a family may have none)."""
    out: dict[str, list[SceneQA]] = {f: [] for f in FAMILIES}
    objs = g["objects"]
    box_of = {o["id"]: o["box"] for o in objs if o["id"] >= 0}
    light_box = g["light"].get("box") if g["light"] else None
    lon, man = g["longitudinal"], g["maneuver"]
    out["action"].append(SceneQA(_pick("action", key, paraphrase),
                                 f"The car is {LONGITUDINAL_PHRASE[lon]} "
                                 f"{MANEUVER_PHRASE[man]}.", "action"))
    if g["cause_asked"] and lon in WHY_VERB:
        c = g["cause"]
        aid = g["cause_actor_id"] if c in ("lead_car", "pedestrian", "parked_car") else -1
        # The light a red-light answer is about is pointed at where its head is seen.
        cause_box = light_box if c == "red_light" else box_of.get(aid)
        out["cause"].append(SceneQA(_pick("cause", key, paraphrase).format(v=WHY_VERB[lon]),
                                    CAUSE_ANSWER[c], "cause", c, aid, cause_box,
                                    sub="cause"))
        # A cause named, drawn regardless of the true one (so the name tells nothing), and
        # answered with the true cause: a correction where the premise is wrong.
        w = list(CAUSE_NAMED)[key % len(CAUSE_NAMED)]
        out["premise"].append(SceneQA(
            _pick("premise", key, paraphrase).format(v=WHY_VERB[lon], c=CAUSE_NAMED[w]),
            CAUSE_ANSWER[c], "premise", c, aid, cause_box, premise_true=w == c,
            sub=f"premise:{w}"))
    on_road = [o for o in objs if o["kind"] == "pedestrian" and o["where"] == "crossing"]
    ahead = sorted((o for o in objs if o["kind"] == "car" and o["where"] == "ego_lane"
                    and o["x_m"] > 0), key=lambda o: o["distance_m"])
    out["exist"].append(SceneQA(_pick("exist_ped", key, paraphrase),
                                "Yes." if on_road else "No.", "exist", "",
                                on_road[0]["id"] if on_road else -1,
                                on_road[0]["box"] if on_road else None))
    out["exist"].append(SceneQA(_pick("exist_car", key, paraphrase),
                                "Yes." if ahead else "No.", "exist", "",
                                ahead[0]["id"] if ahead else -1,
                                ahead[0]["box"] if ahead else None))
    if g["exist_light_asked"]:
        out["exist"].append(SceneQA(_pick("exist_light", key, paraphrase),
                                    "Yes." if g["light"] else "No.", "exist", "", -1,
                                    light_box))
    n_cars = sum(o["kind"] in ("car", "parked_car") for o in objs)
    n_peds = sum(o["kind"] == "pedestrian" for o in objs)
    out["count"].append(SceneQA(_pick("count_car", key, paraphrase),
                                COUNT_ANSWERS[min(n_cars, 3)] + ".", "count"))
    out["count"].append(SceneQA(_pick("count_ped", key, paraphrase),
                                COUNT_ANSWERS[min(n_peds, 3)] + ".", "count"))
    if g["light_asked"]:
        state = g["light"]["state"] if g["light"] else "no light"
        out["status"].append(SceneQA(_pick("status", key, paraphrase),
                                     "There is no traffic light ahead." if state == "no light"
                                     else f"The light is {state}.", "status", "", -1,
                                     light_box))
    out["distance"].append(SceneQA(
        _pick("dist_car", key, paraphrase),
        distance_answer(ahead[0]["distance_m"]) if ahead else NONE_AHEAD, "distance", "",
        ahead[0]["id"] if ahead else -1, ahead[0]["box"] if ahead else None))
    if g["light_asked"]:
        out["distance"].append(SceneQA(
            _pick("dist_line", key, paraphrase),
            distance_answer(g["stop_line_m"]) if g["light"] else NONE_AHEAD, "distance"))
    if lon in ("stopped", "stopping") and g["cause_asked"]:
        if g["light"] is not None and g["light"]["state"] in ("red", "yellow"):
            goes = g["effects"]["red_light"] > 0.3 or (g["cause"] == "red_light")
            out["counterfactual"].append(SceneQA(_pick("cf_light", key, paraphrase),
                                                 "No." if goes else "Yes.", "counterfactual",
                                                 g["cause"]))
        if on_road or g["cause"] == "pedestrian":
            goes = g["effects"]["pedestrian"] > 0.3 or g["cause"] == "pedestrian"
            out["counterfactual"].append(SceneQA(_pick("cf_ped", key, paraphrase),
                                                 "No." if goes else "Yes.", "counterfactual",
                                                 g["cause"]))
    out["unanswerable"].append(SceneQA(_pick("unanswerable", key, paraphrase), REFUSAL,
                                       "unanswerable"))
    return {f: [dataclasses.replace(qa, sub=qa.sub or template_key(qa.question))
                for qa in qas] for f, qas in out.items()}


def template_of(question: str) -> str:
    """The template (with its `{v}`, `{c}` slots) a question was made from; a question of no
    template is its own."""
    for pattern, t in _TEMPLATE_PATTERNS:
        if pattern.fullmatch(question):
            return t
    return question


def _patterns() -> list:
    import re

    out = []
    for train, para in T.values():
        for t in (*train, *para):
            rx = re.escape(t).replace(r"\{v\}", "(.+?)").replace(r"\{c\}", "(.+?)")
            out.append((re.compile(rx), t))
    # The most literal template first: "How come the car is {v} for {c}?" before "... {v}?".
    return sorted(out, key=lambda p: -len(p[1].replace("{v}", "").replace("{c}", "")))


_TEMPLATE_PATTERNS = _patterns()


_KEY_OF_TEMPLATE = {t: k for k, (train, para) in T.items() for t in (*train, *para)}


def template_key(question: str) -> str:
    """The kind of question (its key in `T`: "action", "exist_ped", ...) that a question's
    template belongs to, training phrasing or paraphrase alike; "" for a question of no
    template. Found through `template_of`'s full match: a prefix would put the premise's
    "Why is the car reacting to {c}?" under the cause's "Why is the car {v}?"."""
    return _KEY_OF_TEMPLATE.get(template_of(question), "")
