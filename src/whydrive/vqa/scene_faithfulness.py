"""Faithfulness of scene answers on the agent's own drives: the cause the explainer names
against the cause the drive logged, and what happens when that cause is taken away.

- Cause agreement: frames whose logged action asks for a reason (stopping, slowing down,
  waiting, moving off), every k-th per episode; the cause question ("Why is the car
  stopping?") is asked and the cause its answer names compared with the logged one
  (itself found by intervention on the driver's policy, `agent.causes`).
- Counterfactual faithfulness: frames whose logged cause is an actor (lead car,
  pedestrian, parked car) or a red light are replayed and re-rendered without that actor,
  or with that light green (`vqa.counterfactual`), the previous frame too, and the cause
  question asked again. The actor goes with the rest of its hazard
  (`vqa.counterfactual.whole_hazard`), as the logged effect takes the hazard out of the
  driver's observation: without a queue's first car the picture would still show the
  next one where it stood, and the observation has no car ahead. The one actor alone
  removed is reported beside it, each over the frames its own removal changes. The
  hazard is found by the env's own path test (`RouteHazards.found_without`), asked again
  with each actor it finds taken out until it finds none: every car of a queue along the
  route, round a bend too and never an oncoming one, and every pedestrian the path holds.
  The answer must name another cause (or nothing) instead: a refusal, or any answer
  naming no cause, is no change of explanation and is counted apart
  (`no_cause_in_view`). Beside it: how often the driver's own policy changes its action
  under the same intervention (the logged effect of removing the hazard above
  `CAUSE_MARGIN`; by the cause's definition it always does). A cause the camera does not
  show (a light whose head is above the frame at the stop line) leaves the frame
  unchanged by its removal; those frames are counted apart, since no answer from the
  image can follow them.
- The maneuver part of the answers, as for the maneuver protocols
  (`vqa.faithfulness`): agreement, mirror swap and the blank, noise and shuffled controls,
  with the scene protocol's action question.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

from whydrive.agent.causes import CAUSE_MARGIN
from whydrive.dataset.scene import WHY_VERB, T, cause_question
from whydrive.vqa.counterfactual import Intervention, replay_interventions
from whydrive.vqa.explainer import Explainer
from whydrive.vqa.faithfulness import episode_tables
from whydrive.vqa.scene_eval import CAUSES, cause_of_answer

ACTION_QUESTION = T["action"][0][0]


def cause_frames(drives: list[str | Path], every: int, prev_offset_s: float) -> pd.DataFrame:
    """Every k-th frame (per episode) of those whose action asks for a reason."""
    rows = []
    for d, log, back, rec, t in episode_tables(drives, prev_offset_s):
        if "cause_asked" not in t.columns:
            raise ValueError(f"{d}: recorded without traffic causes; expected a drive "
                             f"recorded with `whydrive drive --traffic light|busy`")
        asked = t.index[t["cause_asked"] & t["longitudinal_action"].isin(list(WHY_VERB))]
        for i in asked[::every]:
            r = t.loc[i]
            rows.append({"drive": str(d), "episode": int(rec["episode"]),
                         "frame": int(r["frame"]),
                         "prev_frame": int(t["frame"][max(0, i - back)]),
                         "image": log.frame_ref(r["image"]),
                         "prev": log.frame_ref(t["image"][max(0, i - back)]),
                         "longitudinal": r["longitudinal_action"], "cause": r["cause"],
                         "cause_actor_id": int(r["cause_actor_id"]),
                         "maneuver": r["maneuver"],
                         "agent_effect": float(r.get(f"effect_{r['cause']}", 0.0))
                         if r["cause"] != "none" else 0.0})
    if not rows:
        raise ValueError(f"{', '.join(map(str, drives))}: no frame asks for a cause")
    return pd.DataFrame(rows)


def names_a_cause(answer) -> bool:
    """Whether an answer's cause (`cause_of_answer`) names one: a refusal's is None, NaN once
    pandas 3 holds it beside strings (which passed an `is not None` test)."""
    return isinstance(answer, str)


def answer_changed(removed, causes) -> list[bool]:
    """Per frame: does the cause named with the cause removed differ from the logged one?
    Only an answer that names another cause (or "nothing") has changed its explanation; a
    refusal names none and is counted apart (`no_cause_in_view`)."""
    return [names_a_cause(a) and a != c for a, c in zip(removed, causes, strict=True)]


def _ask(ex: Explainer, frames, prevs, questions) -> tuple[list[str | None], np.ndarray]:
    p = ex.probabilities(frames, questions, prevs)
    return [cause_of_answer(ex.answers[i]) for i in p.argmax(1)], p.max(1)


def scene_faithfulness(model_dir: str | Path, drives: list[str | Path], every: int = 10,
                       batch: int = 16, progress: bool = True) -> tuple[dict, pd.DataFrame]:
    from tqdm import tqdm

    from whydrive.drivelog.frames import FrameReader

    ex = Explainer(model_dir)
    df = cause_frames(drives, every, ex.prev_offset_s)
    preds, confs = [], []
    with FrameReader() as reader:
        for s in tqdm(range(0, len(df), batch), disable=not progress, desc="cause answers"):
            part = df.iloc[s:s + batch]
            both = reader.read_many([*part["image"], *part["prev"]])  # each video once
            p, c = _ask(ex, both[:len(part)], both[len(part):],
                        [cause_question(v) for v in part["longitudinal"]])
            preds += p
            confs += list(c)
    df["pred"], df["conf"] = preds, confs
    df["agree"] = df["pred"] == df["cause"]
    # Counterfactuals: replay each episode once, rendering the frame and its previous
    # frame with the intervention.
    df["intervention"] = [Intervention.for_cause(c, a) for c, a in
                          zip(df["cause"], df["cause_actor_id"], strict=True)]
    cf = df[df["intervention"].notna()]
    renders: dict[tuple, tuple[np.ndarray, np.ndarray, float]] = {}
    wholes: dict[tuple, Intervention] = {}
    for (drive, ep), g in tqdm(list(cf.groupby(["drive", "episode"])), disable=not progress,
                               desc="replaying interventions"):
        wanted: dict[int, list[Intervention]] = {}
        for r in g.itertuples():
            for f in (r.frame, r.prev_frame):
                wanted.setdefault(f, [])
                if r.intervention not in wanted[f]:
                    wanted[f].append(r.intervention)
        for out in replay_interventions(drive, {ep: wanted}, whole=True):
            for iv, img in out.variants.items():
                renders[(drive, ep, out.frame, iv)] = (img, out.original, out.logged_diff)
            for iv, w in out.wholes.items():
                wholes[(drive, ep, out.frame, iv)] = w
    rows = list(cf.itertuples())

    def key(r, f, whole: bool) -> tuple:
        iv = r.intervention
        return (r.drive, r.episode, f,
                wholes.get((r.drive, r.episode, f, iv), iv) if whole else iv)

    def removed(rows: list, whole: bool) -> tuple[list, list]:
        """The cause answers with the cause removed (its whole hazard, or the actor alone)
        and whether that changed the frame or its previous frame."""
        after, in_view = [], []
        for s in tqdm(range(0, len(rows), batch), disable=not progress,
                      desc="cause removed" + ("" if whole else " (actor alone)")):
            part = rows[s:s + batch]
            got = [(renders.get(key(r, r.frame, whole)),
                    renders.get(key(r, r.prev_frame, whole))) for r in part]
            ok = [i for i, (a, b) in enumerate(got) if a is not None and b is not None]
            p = [None] * len(part)
            if ok:
                names, _ = _ask(ex, [got[i][0][0] for i in ok], [got[i][1][0] for i in ok],
                                [cause_question(part[i].longitudinal) for i in ok])
                for i, n in zip(ok, names, strict=True):
                    p[i] = n
            after += p
            in_view += [a is not None and b is not None and
                        bool((a[0] != a[1]).any() or (b[0] != b[1]).any()) for a, b in got]
        return after, in_view

    after, in_view = removed(rows, whole=True)
    # Actors removed beyond the logged one, at the frame or its previous frame.
    extra = [max(len(key(r, f, True)[3].also) for f in (r.frame, r.prev_frame)) for r in rows]
    # The actor alone removed, where that is less than its hazard (at either frame).
    wider = [i for i, r in enumerate(rows) if key(r, r.frame, True) != key(r, r.frame, False)
             or key(r, r.prev_frame, True) != key(r, r.prev_frame, False)]
    alone, alone_in_view = list(after), list(in_view)
    for i, a, v in zip(wider, *removed([rows[i] for i in wider], whole=False), strict=True):
        alone[i], alone_in_view[i] = a, v
    replay_diff = [renders[(r.drive, r.episode, r.frame, r.intervention)][2]
                   if (r.drive, r.episode, r.frame, r.intervention) in renders
                   else float("nan") for r in rows]
    cf = cf.assign(pred_removed=after, cause_in_view=in_view, also_removed=extra,
                   pred_removed_alone=alone, cause_in_view_alone=alone_in_view,
                   replay_diff=replay_diff)
    cf["changed"] = answer_changed(cf["pred_removed"], cf["cause"])
    cf["changed_alone"] = answer_changed(cf["pred_removed_alone"], cf["cause"])
    cf["agent_changes"] = cf["agent_effect"] > CAUSE_MARGIN
    df = df.join(cf[["pred_removed", "cause_in_view", "replay_diff", "changed",
                     "agent_changes", "also_removed", "pred_removed_alone",
                     "cause_in_view_alone", "changed_alone"]])
    res = summarize_scene(df)
    res.update(model=ex.config.kind, every=every)
    return res, df


def summarize_scene(df: pd.DataFrame) -> dict:
    conf = np.zeros((len(CAUSES), len(CAUSES) + 1), dtype=int)
    for c, p in zip(df["cause"], df["pred"], strict=True):
        if c in CAUSES:
            conf[CAUSES.index(c), CAUSES.index(p) if p in CAUSES else len(CAUSES)] += 1
    res = {"frames": len(df), "cause_agreement": float(df["agree"].mean()),
           "cause_agreement_per_cause": {c: float(df.loc[df["cause"] == c, "agree"].mean())
                                         for c in CAUSES if (df["cause"] == c).any()},
           "cause_confusion": {"labels": list(CAUSES), "matrix": conf[:, :-1].tolist(),
                               "other": conf[:, -1].tolist()},
           "confidence": float(df["conf"].mean())}
    cf = df[df["changed"].notna()] if "changed" in df else df.iloc[:0]
    if len(cf):
        seen = cf[cf["cause_in_view"].astype(bool)]
        # Frames from before the whole hazard (no actor-alone columns): the same frames.
        for col, like in (("cause_in_view_alone", "cause_in_view"),
                          ("changed_alone", "changed")):
            if col not in cf:
                cf = cf.assign(**{col: cf[like]})
        if "also_removed" not in cf:
            cf = cf.assign(also_removed=0)
        alone = cf[cf["cause_in_view_alone"].astype(bool)]
        res["counterfactual"] = {
            "frames": len(cf), "frames_cause_in_view": len(seen),
            "causal_faithfulness": float(seen["changed"].mean()) if len(seen) else None,
            "causal_faithfulness_all_frames": float(cf["changed"].mean()),
            "no_cause_in_view": float((~seen["pred_removed"].map(names_a_cause)).mean())
            if len(seen) else None,
            "agent_changes_action": float(cf["agent_changes"].mean()),
            "frames_hazard_wider": int((cf["also_removed"] > 0).sum()),
            "causal_faithfulness_actor_alone": float(alone["changed_alone"].mean())
            if len(alone) else None,
            "per_cause": {c: {"frames": int((cf["cause"] == c).sum()),
                              "in_view": int((seen["cause"] == c).sum()),
                              "changed_in_view": float(seen.loc[seen["cause"] == c,
                                                                "changed"].mean())
                              if (seen["cause"] == c).any() else None,
                              "changed_all": float(cf.loc[cf["cause"] == c, "changed"].mean()),
                              "hazard_wider": int(((cf["cause"] == c)
                                                   & (cf["also_removed"] > 0)).sum()),
                              "changed_actor_alone": float(alone.loc[alone["cause"] == c,
                                                                     "changed_alone"].mean())
                              if (alone["cause"] == c).any() else None,
                              "agent_changes": float(cf.loc[cf["cause"] == c,
                                                            "agent_changes"].mean())}
                          for c in CAUSES if (cf["cause"] == c).any()},
            "replay_logged_diff_max": float(np.nanmax(cf["replay_diff"].astype(float))),
            "replay_logged_diff_mean": float(np.nanmean(cf["replay_diff"].astype(float)))}
    return res


def _fmt(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.3f}"


def write_scene_faithfulness(out: Path, res: dict, df: pd.DataFrame,
                             maneuver: dict | None = None) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    lines = ["# Scene faithfulness on the agent's drives", "",
             f"Cause answers on {res['frames']} frames that ask for a reason: agreement with "
             f"the logged cause **{res['cause_agreement']:.3f}**.", "",
             "| logged cause | frames | agreement |", "|---|---|---|"]
    for c, a in res["cause_agreement_per_cause"].items():
        lines.append(f"| {c} | {int((df['cause'] == c).sum())} | {a:.3f} |")
    cf = res.get("counterfactual")
    if cf:
        lines += ["", "## Remove the cause, and the answer changes", "",
                  f"{cf['frames']} frames whose cause is an actor or a red light, re-rendered "
                  f"without it (the light green); in {cf['frames_cause_in_view']} the cause "
                  f"is in view (removing it changes the frame or its previous frame). "
                  f"The whole hazard is removed, as from the driver's observation: in "
                  f"{cf['frames_hazard_wider']} frames that is more than the one actor (the "
                  f"cars queued behind a removed lead car, the other pedestrian in the "
                  f"path). With the one actor alone removed, the answer changes on "
                  f"{_fmt(cf['causal_faithfulness_actor_alone'])} (cause in view).", "",
                  f"Causal faithfulness (the answer names another cause or nothing, cause "
                  f"in view): **{_fmt(cf['causal_faithfulness'])}**; over all these frames "
                  f"{cf['causal_faithfulness_all_frames']:.3f}; a refusal or an answer "
                  f"naming no cause is no change (in view: "
                  f"{_fmt(cf.get('no_cause_in_view'))} of them). The agent's own policy "
                  f"changes its action under the same intervention on "
                  f"{cf['agent_changes_action']:.3f} of them. Replay check: mean absolute "
                  f"difference of the re-rendered frame to the logged JPEG "
                  f"{cf['replay_logged_diff_mean']:.2f} (max {cf['replay_logged_diff_max']:.2f})"
                  f" of 255.", "",
                  "| cause | frames | in view | answer changed (in view) | changed (all) | "
                  "agent changes | hazard wider | changed, actor alone |",
                  "|---|---|---|---|---|---|---|---|"]
        for c, r in cf["per_cause"].items():
            civ = "" if r["changed_in_view"] is None else f"{r['changed_in_view']:.3f}"
            lines.append(f"| {c} | {r['frames']} | {r['in_view']} | {civ} | "
                         f"{r['changed_all']:.3f} | {r['agent_changes']:.3f} | "
                         f"{r['hazard_wider']} | {_fmt(r['changed_actor_alone'])} |")
    if maneuver:
        lines += ["", "## The maneuver part (action question)", "", "| measure | value |",
                  "|---|---|"]
        for k in ("frames", "agreement", "mirror_swap_rate", "blank_accuracy",
                  "noise_accuracy", "shuffled_accuracy", "chance", "balanced_agreement",
                  "balanced_shuffled_accuracy", "balanced_chance", "flip_rate"):
            v = maneuver.get(k)
            lines.append(f"| {k} | {v:.3f} |" if isinstance(v, float) else f"| {k} | {v} |")
    (out / "report.md").write_text("\n".join(lines) + "\n")
    (out / "scene_faithfulness.json").write_text(json.dumps(
        {**res, **({"maneuver": maneuver} if maneuver else {})}, indent=1))
    df.drop(columns=["intervention"]).to_csv(out / "frames.csv", index=False)
    return out / "report.md"
