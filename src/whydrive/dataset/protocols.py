"""Question-answer protocols about the car's action.

- `paper`: Table I of the paper, one question and one answer per category (PAPER.md s.2).
  Each question names the action, so its answer can be read off the question (s.6).
- `neutral`: questions that do not name the action ("What is the car doing?", "Why is the
  car doing this?", "What is the road ahead like?"); every one is answered with the action
  and its cause ("The car is turning left because the road is bending to the left."), one
  answer per category, so the answer must come from the image.
- `premise`: the true why-question (answered with its cause) and why-questions naming each
  wrong action (answered with a correction).

Every protocol phrases its questions with several training templates and keeps a separate
set of templates for the paraphrase test split.
"""

from __future__ import annotations

from dataclasses import dataclass

from whydrive.world.maneuver import MANEUVERS, Maneuver

PROTOCOLS = ("paper", "neutral", "premise")

# Paper Table I, verbatim.
PAPER_TABLE_I: dict[Maneuver, tuple[str, str]] = {
    Maneuver.GO_STRAIGHT: ("Why is the car going straight?", "Because the road is clear."),
    Maneuver.TURN_LEFT: ("Why is the car turning to the left?",
                         "Because the road is bending to the left."),
    Maneuver.TURN_LEFT_AT_JUNCTION: (
        "Why is the car turning left at T-junction?",
        "Because there is no obstacle on the right side and turning left can be performed "
        "safely."),
    Maneuver.TURN_RIGHT: ("Why is the car turning to the right?",
                          "Because the road is bending to the right."),
    Maneuver.TURN_RIGHT_AT_JUNCTION: (
        "Why is the car turning right at T-junction?",
        "Because there is no obstacle on the left side and turning right can be performed "
        "safely."),
}

ACTION = {
    Maneuver.GO_STRAIGHT: "going straight",
    Maneuver.TURN_LEFT: "turning left",
    Maneuver.TURN_RIGHT: "turning right",
    Maneuver.TURN_LEFT_AT_JUNCTION: "turning left at the T-junction",
    Maneuver.TURN_RIGHT_AT_JUNCTION: "turning right at the T-junction",
}
CAUSE = {m: PAPER_TABLE_I[m][1][len("Because "):-1] for m in MANEUVERS}
ROAD_AHEAD = {
    Maneuver.GO_STRAIGHT: "The road ahead is straight and clear.",
    Maneuver.TURN_LEFT: "The road ahead bends to the left.",
    Maneuver.TURN_RIGHT: "The road ahead bends to the right.",
    Maneuver.TURN_LEFT_AT_JUNCTION: "The road meets a T-junction and the car takes the branch "
                                    "to the left.",
    Maneuver.TURN_RIGHT_AT_JUNCTION: "The road meets a T-junction and the car takes the branch "
                                     "to the right.",
}

# Templates: (training, held-out paraphrase). {a} is the action phrase of ACTION.
WHY_ACTION = (("Why is the car {a}?", "Why is the vehicle {a}?",
               "For what reason is the car {a}?"),
              ("How come the car is {a}?", "What is the reason the ego vehicle is {a}?"))
NEUTRAL = {
    "what": (("What is the car doing?", "What is the vehicle doing at the moment?",
              "What action is the car taking?"),
             ("Describe what the car is doing.", "Which maneuver is the ego vehicle performing?")),
    "why": (("Why is the car doing this?", "Why is the car moving this way?",
             "What is the reason for the car's action?"),
            ("Explain the car's current action.", "For what reason does the vehicle act like "
                                                  "this?")),
    "road": (("What is the road ahead like?", "How does the road continue ahead?",
              "Describe the road in front of the car."),
             ("What shape does the road ahead have?", "Where does the road lead from here?")),
}
PAPER_PARAPHRASE = {
    Maneuver.GO_STRAIGHT: "How come the car is going straight?",
    Maneuver.TURN_LEFT: "How come the car is turning to the left?",
    Maneuver.TURN_LEFT_AT_JUNCTION: "How come the car is turning left at the T-junction?",
    Maneuver.TURN_RIGHT: "How come the car is turning to the right?",
    Maneuver.TURN_RIGHT_AT_JUNCTION: "How come the car is turning right at the T-junction?",
}


@dataclass(frozen=True)
class QA:
    question: str
    answer: str
    qtype: str
    """Causal (why), Descriptive (what, road) or FalsePremise."""
    premise_true: bool = True


def _pick(templates: tuple[str, ...], key: int) -> str:
    return templates[key % len(templates)]


def what_answer(m: Maneuver) -> str:
    return f"The car is {ACTION[m]}."


def why_answer(m: Maneuver) -> str:
    return f"The car is {ACTION[m]} because {CAUSE[m]}."


def correction(m: Maneuver, named: Maneuver) -> str:
    return f"The car is not {ACTION[named]}; it is {ACTION[m]} because {CAUSE[m]}."


def questions_for(protocol: str, m: Maneuver, key: int, paraphrase: bool = False) -> list[QA]:
    """The questions of `protocol` about a frame whose maneuver is `m`.

    `key` picks the template deterministically (e.g. a frame counter), so that templates are
    spread evenly over a dataset; `paraphrase` uses the held-out templates.
    """
    side = 1 if paraphrase else 0
    if protocol == "paper":
        q = PAPER_PARAPHRASE[m] if paraphrase else PAPER_TABLE_I[m][0]
        return [QA(q, PAPER_TABLE_I[m][1], "Causal")]
    if protocol == "neutral":
        # One answer per category, whatever the question: the question's wording then
        # tells nothing about the answer, and a question-only model is left at chance.
        return [QA(_pick(NEUTRAL["what"][side], key), why_answer(m), "Descriptive"),
                QA(_pick(NEUTRAL["why"][side], key), why_answer(m), "Causal"),
                QA(_pick(NEUTRAL["road"][side], key), why_answer(m), "Descriptive")]
    if protocol == "premise":
        out = [QA(_pick(WHY_ACTION[side], key).format(a=ACTION[m]), PAPER_TABLE_I[m][1],
                  "Causal")]
        for k, other in enumerate(x for x in MANEUVERS if x != m):
            out.append(QA(_pick(WHY_ACTION[side], key + k + 1).format(a=ACTION[other]),
                          correction(m, other), "FalsePremise", premise_true=False))
        return out
    raise ValueError(f"protocol is {protocol!r}, expected one of {', '.join(PROTOCOLS)}")


def all_answers(protocol: str) -> list[str]:
    """Every answer the protocol can give, in a fixed order (the answer list)."""
    seen: dict[str, None] = {}
    for m in MANEUVERS:
        for qa in questions_for(protocol, m, 0):
            seen.setdefault(qa.answer, None)
    return list(seen)


def maneuver_of_answer(answer: str) -> Maneuver | None:
    """The maneuver an answer says the car performs (for faithfulness checks); the scene
    protocol's action answers ("The car is stopping in a left bend.") name one too."""
    from whydrive.dataset.scene import MANEUVER_PHRASE

    for m in MANEUVERS:
        if answer.startswith("The car is ") and answer.endswith(f" {MANEUVER_PHRASE[m.value]}."):
            return m
        if answer in (PAPER_TABLE_I[m][1], what_answer(m), why_answer(m), ROAD_AHEAD[m]):
            return m
        if answer.startswith("The car is not") and answer.endswith(
                f"it is {ACTION[m]} because {CAUSE[m]}."):
            return m
    return None
