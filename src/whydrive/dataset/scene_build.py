"""Building a scene-protocol dataset (`dataset build --protocol scene`): frames drawn from
traffic drives, every family's questions asked (`dataset.scene`), balanced per family, kind
and split, and the counterfactual frames added (`dataset.scene_counterfactual`).
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import replace

import numpy as np
import pandas as pd

from whydrive.dataset.scene import (
    CAUSE_ANSWER,
    FAMILIES,
    SCENE_VERSION,
    VISIBLE_MIN,
    VISIBLE_PX_MIN,
    SceneQA,
    _pick,
    green_light_box,
    light_view,
    questions,
    scene_graph,
)


def balanced_take(answers: list[str], budget: int, rng: np.random.Generator,
                  prior: Counter | None = None) -> list[int]:
    """Indices of `answers` (one per candidate) to keep: `budget` in all, the answers as even
    as their counts allow (water-filling), chosen at random within each answer.

    `prior` counts answers the family already holds from elsewhere (the counterfactual
    frames' cause questions): the water is then filled on top of them, so an answer they
    give often is taken less often here."""
    by: dict[str, list[int]] = {}
    for i, a in enumerate(answers):
        by.setdefault(a, []).append(i)
    left = min(budget, len(answers))
    if prior:
        takes = _fill_over(by, left, prior)
        out = []
        for a in sorted(by):
            idx = by[a]
            out.extend(idx[j] for j in rng.choice(len(idx), size=takes[a], replace=False))
        return sorted(out)
    keys = sorted(by, key=lambda a: (len(by[a]), a))
    out = []
    for n, a in enumerate(keys):
        share = left // (len(keys) - n)
        take = min(share, len(by[a]))
        idx = by[a]
        out.extend(idx[j] for j in rng.choice(len(idx), size=take, replace=False))
        left -= take
    return sorted(out)


def _fill_over(by: dict[str, list[int]], budget: int, prior: Counter) -> dict[str, int]:
    """How many of each answer to take so that prior + take is as level as the candidates
    allow, `budget` in all: the highest level L at which the takes still fit, then one more
    for the answers (alphabetical) that can reach L + 1 while budget is left."""
    room = {a: len(v) for a, v in by.items()}

    def takes(level: int) -> dict[str, int]:
        return {a: max(0, min(room[a], level - prior.get(a, 0))) for a in room}

    lo, hi = 0, max(room.values(), default=0) + max(prior.values(), default=0)
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if sum(takes(mid).values()) <= budget:
            lo = mid
        else:
            hi = mid - 1
    out = takes(lo)
    left = budget - sum(out.values())
    for a in sorted(room):
        if left <= 0:
            break
        if out[a] < room[a] and prior.get(a, 0) + out[a] == lo:
            out[a] += 1
            left -= 1
    return out


def entropy_and_majority(answers: list[str]) -> dict:
    c = Counter(answers)
    n = sum(c.values())
    if not n:
        return {"questions": 0}
    p = np.array(list(c.values())) / n
    k = len(c)
    return {"questions": n, "answers": k, "entropy_bits": round(float(-(p * np.log2(p)).sum()),
                                                                3),
            "max_entropy_bits": round(math.log2(k), 3) if k > 1 else 0.0,
            "majority": c.most_common(1)[0][0], "majority_share": round(float(p.max()), 4),
            "uniform_share": round(1 / k, 4)}


def question_only_ceiling(qas: list[SceneQA]) -> float:
    """The best share of `qas` that any model reading only the question could answer
    right: each distinct question answered with its most common answer among them. An
    upper bound for every question-only model on these very questions."""
    by: dict[str, Counter] = {}
    for qa in qas:
        by.setdefault(qa.question, Counter())[qa.answer] += 1
    n = sum(sum(c.values()) for c in by.values())
    return round(sum(c.most_common(1)[0][1] for c in by.values()) / n, 4) if n else 0.0


CAUSE_FRAME_SHARE = 0.4
"""Share of the frames drawn from those that ask for a cause (at most all there are); the
test split's always, the training split's by default (`BuildConfig.train_cause_frame_share`)."""
QUESTIONS_PER_FRAME = 9.0
"""`size` frames give about this many questions each (the families' budgets)."""


TEST_MAJORITY_SLACK = 0.05
"""A test family's majority share stays within this of 1/k (`BuildConfig.train_majority_slack`
is the training split's)."""


def _budget(answers: list[str], target: int, slack: float = TEST_MAJORITY_SLACK) -> int:
    """The largest number of questions, at most `target`, whose balanced take leaves the
    family's majority share within `slack` of 1/k (as far as the counts allow)."""
    k = len(set(answers))
    if k <= 1:
        return min(target, len(answers))
    b = min(target, len(answers))
    counts = sorted(Counter(answers).values())
    floor = k * counts[0]
    while b > floor:
        # The water-filling's largest share at budget b.
        left, share = b, 0
        for n, c in enumerate(counts):
            share = left // (k - n)
            left -= min(share, c)
        if share / b <= 1 / k + slack:
            return b
        b = max(floor, int(b * 0.9))
    return b


def _budget_over(answers: list[str], target: int, prior: Counter,
                 slack: float = TEST_MAJORITY_SLACK) -> int:
    """`_budget` with `prior` counted in: the largest number of questions, at most `target`,
    whose take filled over `prior` (`balanced_take(prior=...)`) leaves the family's majority
    share, prior included, within `slack` of 1/k; where none does (the prior alone tips the
    family), the number that leaves it most even.

    `_budget` ignores the prior, so a prior larger than the family's even share (4,000
    counterfactual frames, 3,443 of them "nothing") is not evened out: the real frames fill
    up to the level around it and the prior's answer stays the majority (0.333 of the cause
    family against 1/5)."""
    by = {}
    for i, a in enumerate(answers):
        by.setdefault(a, []).append(i)
    k = len(set(by) | {a for a, n in prior.items() if n})
    top = min(target, len(answers))
    if k <= 1 or top == 0:
        return top

    def majority(b: int) -> float:
        takes = _fill_over(by, b, prior)
        total = Counter(prior)
        total.update(takes)
        return max(total.values()) / sum(total.values())

    # Tried from the largest down, in steps of 5% and at the size that fills every answer
    # up to the prior's largest count and no further (where the prior alone tips the
    # family, the most even it can be).
    high = max(prior.values())
    level = sum(min(len(v), max(0, high - prior.get(a, 0))) for a, v in by.items())
    sizes, b = {min(top, level)}, top
    while b > 0:
        sizes.add(b)
        b = int(b * 0.95)
    best, best_share = top, 1.0
    for b in sorted(sizes - {0}, reverse=True):
        share = majority(b)
        if share <= 1 / k + slack:
            return b
        if share < best_share:
            best, best_share = b, share
    return best


def build_scene_dataset(drives, out, cfg) -> dict:
    """`dataset build --protocol scene`: frames of traffic drives, questions of every
    family, balanced per family and split (module docstring). `cfg.size` is the number of
    frames drawn before balancing ("paper" is refused)."""
    from pathlib import Path

    from whydrive.config import to_dict
    from whydrive.dataset.build import _split_episodes, load_frames, prev_offset_frames, segments
    from whydrive.dataset.layout import Sample, write_dataset
    from whydrive.drivelog.reader import DriveLog

    try:
        size = int(cfg.size)
    except ValueError:
        raise ValueError(f"size is {cfg.size!r}, expected a number of frames (the scene "
                         f"protocol has no paper split)") from None
    frames, sources = load_frames(drives)
    if "light_state" not in frames.columns or frames["light_state"].isna().any():
        bad = [s["path"] for s in sources
               if "light_state" not in DriveLog(s["path"]).frames().columns]
        raise ValueError(f"{bad[0] if bad else drives[0]}: recorded without traffic; the scene "
                         f"protocol needs drives recorded with `whydrive drive --traffic "
                         f"light|busy`")
    rng = np.random.default_rng(cfg.seed)
    df = segments(frames, cfg.safety_margin_s, 0.0)
    df["pool"] = _split_episodes(df, cfg, rng)
    safe = df[df["safe"] & df["pool"].isin(["train", "test"])].reset_index(drop=True)
    # Frames: `size` in all, the test share from the test pool.
    n_test = round(size * cfg.test_episode_fraction)
    picked = []
    for split, n in (("train", size - n_test), ("test", n_test)):
        pool = safe[safe["pool"] == split]
        if len(pool) < n:
            raise ValueError(f"only {len(pool)} safe {split} frames in the drives, {n} needed: "
                             f"record more routes or ask for a smaller --size")
        # A share from the frames that ask for a cause (the car stops, slows or starts),
        # rarer than cruising, spread over the causes as evenly as the drives allow (most
        # waiting is at red lights: drawn uniformly, the cause family's balance would then
        # keep a few hundred of thousands); the rest uniformly.
        asked = np.flatnonzero(pool["cause_asked"].to_numpy())
        share = cfg.train_cause_frame_share if split == "train" else CAUSE_FRAME_SHARE
        n_asked = min(len(asked), round(n * share))
        causes = pool["cause"].to_numpy()[asked]
        first = asked[balanced_take(list(causes), n_asked, rng)]
        rest = np.setdiff1d(np.arange(len(pool)), first)
        second = rng.choice(rest, size=n - n_asked, replace=False)
        picked.append(pool.iloc[np.sort(np.concatenate([first, second]))].assign(split=split))
    chosen = pd.concat(picked, ignore_index=True)
    # The actors each chosen frame shows.
    actors_of: dict[tuple[int, int], pd.DataFrame] = {}
    for i, src in enumerate(sources):
        log = DriveLog(src["path"])
        eps = set(chosen.loc[chosen["drive"] == i, "episode"])
        for ep in sorted(eps):
            a = log.actors(ep)
            for f, g in a.groupby("frame"):
                actors_of[(i, ep, int(f))] = g
    empty = pd.DataFrame(columns=["visible", "visible_px"])
    fps_of = {src["index"]: src["fps"] for src in sources}
    source_of = {(d, e, f): s for d, e, f, s in
                 zip(frames["drive"], frames["episode"], frames["frame"], frames["source"],
                     strict=True)}
    per_split: dict[str, dict[str, list[tuple[int, SceneQA]]]] = {}
    graphs = []
    for j, r in enumerate(chosen.itertuples()):
        g = scene_graph(r, actors_of.get((r.drive, r.episode, r.frame), empty))
        graphs.append(g)
        fam = questions(g, j)
        if cfg.nothing_points_at_light and r.split == "train":
            fam = _nothing_at_light(fam, green_light_box(g))
        for f, qas in fam.items():
            for qa in qas:
                per_split.setdefault(r.split, {}).setdefault(f, []).append((j, qa))
    keep: dict[int, list[SceneQA]] = {}
    families_card: dict[str, dict] = {}
    target = round(size * QUESTIONS_PER_FRAME / len(FAMILIES))

    def take(split: str, f: str, prior: Counter | None = None) -> list[tuple[int, SceneQA]]:
        cands = per_split.get(split, {}).get(f, [])
        share = target if split == "train" else round(target * cfg.test_episode_fraction
                                                     / (1 - cfg.test_episode_fraction))
        subs = sorted({qa.sub for _, qa in cands})
        parts = {sub: [(j, qa) for j, qa in cands if qa.sub == sub] for sub in subs}
        slack = cfg.train_majority_slack if split == "train" else TEST_MAJORITY_SLACK
        if prior and cfg.balance_counterfactual:
            budgets = {sub: _budget_over([qa.answer for _, qa in parts[sub]],
                                         share // len(subs), prior, slack) for sub in subs}
        else:
            budgets = {sub: _budget([qa.answer for _, qa in parts[sub]], share // len(subs),
                                    slack) for sub in subs}
        answer_sets = [{qa.answer for _, qa in parts[sub]} for sub in subs]
        if len(subs) > 1 and not set.intersection(*answer_sets):
            # Kinds with answers of their own (none since protocol version 2, whose distance
            # kinds share their bins): as many of each, so that the family is as even as
            # each kind.
            budgets = dict.fromkeys(subs, min(budgets.values()))
        kept = []
        for sub in subs:
            answers = [qa.answer for _, qa in parts[sub]]
            for i in balanced_take(answers, budgets[sub], rng, prior):
                kept.append(parts[sub][i])
        return kept

    def record(split: str, f: str, kept: list[tuple[int, SceneQA]],
               extra: list[SceneQA] = ()) -> None:
        for j, qa in kept:
            keep.setdefault(j, []).append(qa)
        qas = [qa for _, qa in kept] + list(extra)
        families_card[split][f] = entropy_and_majority([qa.answer for qa in qas])
        if qas:
            families_card[split][f]["question_only_ceiling"] = question_only_ceiling(qas)

    # The training split's cause family comes last, after the counterfactual frames: their
    # cause questions are part of it, and most of them answer "nothing" (the cause removed,
    # most often nothing else holds the car back), so the family is balanced with them
    # counted in. Balanced before them, it was 39% "nothing" (runs/scene-ds8). Last with or
    # without them, so that the rest of the dataset is drawn alike either way.
    for split in ("train", "test"):
        families_card[split] = {}
        for f in FAMILIES:
            if (split, f) != ("train", "cause"):
                record(split, f, take(split, f))
    cf_frames = []
    if cfg.counterfactual > 0:
        from whydrive.dataset import scene_counterfactual as scf

        back = {src["index"]: prev_offset_frames(src["fps"], cfg.prev_offset_s)
                for src in sources}
        # Drawn from the frames the other families keep (nearly every frame drawn), so that
        # each counterfactual frame's original is in the dataset beside it.
        cf_frames = scf.draw(chosen[chosen.index.isin(keep)], cfg.counterfactual,
                             {src["index"]: src for src in sources}, Path(out), back, rng,
                             rounds=cfg.counterfactual_rounds, progress=True)
    from_cf = Counter(CAUSE_ANSWER[cf.cause] for cf in cf_frames)
    kept = take("train", "cause", from_cf)
    for j, _ in kept:
        keep.setdefault(j, [])
    # The keys the counterfactual samples will get (after the training frames), so that the
    # card's question-only ceiling reads the very questions they are asked.
    first_key = sum(1 for j, r in enumerate(chosen.itertuples())
                    if r.split == "train" and j in keep)
    record("train", "cause", kept, [_counterfactual_qa(cf, first_key + i, actors_of, empty,
                                                       cfg.nothing_points_at_light)
                                    for i, cf in enumerate(cf_frames)])
    if cf_frames:
        families_card["train"]["cause"]["counterfactual_questions"] = len(cf_frames)
    families_card["train"] = {f: families_card["train"][f] for f in FAMILIES
                              if f in families_card["train"]}
    samples = []
    key = 0
    splits = [("train", False), ("test", False)] + ([("test_paraphrase", True)]
                                                    if cfg.paraphrase else [])
    for split, para in splits:
        base = "test" if split == "test_paraphrase" else split
        for j, r in enumerate(chosen.itertuples()):
            if r.split != base or j not in keep:
                continue
            qas = keep[j]
            if para:
                # The same frames and answers, asked with the held-out templates.
                fam = questions(graphs[j], j, paraphrase=True)
                # Matched by kind too: "is there a car ahead?" and "is there a pedestrian on
                # the road?" can both be "No.".
                alt = {(qa.family, qa.sub, qa.answer): qa for qas2 in fam.values()
                       for qa in qas2}
                qas = [alt.get((qa.family, qa.sub, qa.answer), qa) for qa in qas]
            image = f"images/{r.town}/d{r.drive}_e{r.episode:06d}_{r.frame:06d}.jpg"
            prev = max(0, r.frame - prev_offset_frames(fps_of[r.drive], cfg.prev_offset_s))
            prev_image = f"images/{r.town}/d{r.drive}_e{r.episode:06d}_{prev:06d}.jpg"
            samples.append((Sample(split, Path(r.source), image, r.town, r.maneuver,
                                   r.segment, key, Path(source_of[(r.drive, r.episode, prev)]),
                                   prev_image), qas))
            key += 1
        if split == "train":
            for cf in cf_frames:
                samples.append(_counterfactual_sample(cf, key, Path(out), actors_of, empty,
                                                      cfg.nothing_points_at_light))
                key += 1
    answers = sorted({qa.answer for _, qas in samples for qa in qas})
    objects = {f"images/{r.town}/d{r.drive}_e{r.episode:06d}_{r.frame:06d}.jpg":
               graphs[j]["objects"] for j, r in enumerate(chosen.itertuples()) if j in keep}
    info = {"protocol": "scene", "scene_version": SCENE_VERSION, "seed": cfg.seed,
            "size": cfg.size,
            "prev_offset_s": cfg.prev_offset_s, "config": to_dict(cfg), "sources": sources,
            "families": families_card,
            **({"counterfactual": scf.card(cf_frames)} if cfg.counterfactual > 0 else {}),
            "label_source": "drive log ground truth: rows (lights, hazards, longitudinal "
                            "action, cause by intervention) and actors tables"}
    card = write_dataset(Path(out), samples, info, answers)
    write_objects(Path(out), objects)
    return card


OBJECTS_FILE = "objects.json"
OBJECTS_FORMAT, OBJECTS_VERSION = "whydrive.objects", 1


def write_objects(root, objects: dict[str, list[dict]]) -> None:
    """`objects.json`: every object each frame of the dataset shows, by image path: kind,
    id (the actor's; the light's own id for the light) and box (frame pixels; None for a
    light whose head is not seen whole). The very objects the count questions count, so a
    model can learn to count from where each one is, not only from the answers
    (`vqa.density`). Counterfactual frames are left out: what they show is their original
    less its cause."""
    from whydrive.dataset.layout import _dump

    # Only the light's scene-graph entry has a light_id (its actor id is -1).
    frames = {img: [{"kind": o["kind"], "id": int(o.get("light_id", o["id"])),
                     "box": None if o["box"] is None else [round(float(v), 1)
                                                           for v in o["box"]]}
                    for o in objs] for img, objs in sorted(objects.items())}
    _dump(root / OBJECTS_FILE, {"format": OBJECTS_FORMAT, "version": OBJECTS_VERSION,
                                "visible_min": VISIBLE_MIN, "visible_px_min": VISIBLE_PX_MIN,
                                "frames": frames})


def _nothing_at_light(fam: dict[str, list[SceneQA]],
                      box: tuple[float, float, float, float] | None) -> dict[str, list[SceneQA]]:
    """The frame's "nothing is in its way" answers (cause and premise; they name no object,
    so they have no box) given the box of its green light head, where one is seen whole:
    without it, where the first glimpse should look for a "nothing" is never trained."""
    if box is None:
        return fam
    return {f: [replace(qa, box=box) if f in ("cause", "premise") and qa.cause == "none"
                else qa for qa in qas] for f, qas in fam.items()}


def _counterfactual_sample(cf, key: int, root, actors_of: dict, empty: pd.DataFrame,
                           at_light: bool = False):
    """A counterfactual frame (`dataset.scene_counterfactual`) as a training sample with its
    one question: why the car acts as it does without the cause it had."""
    from whydrive.dataset.layout import Sample

    r = cf.row
    return (Sample("train", root / cf.image, cf.image, r.town, r.maneuver, r.segment, key,
                   root / cf.prev_image, cf.prev_image),
            [_counterfactual_qa(cf, key, actors_of, empty, at_light)])


def _counterfactual_qa(cf, key: int, actors_of: dict, empty: pd.DataFrame,
                       at_light: bool = False) -> SceneQA:
    """The counterfactual frame's cause question, answered with the cause left once the
    recorded one is removed, with the box of what it names; with `at_light`, a "nothing"
    answer points at the ego's light head where it is seen whole and green (a red light
    removed is its head switched green: the same box)."""
    r = cf.row
    aid = cf.actor_id if cf.cause in ("lead_car", "pedestrian", "parked_car") else -1
    box = None
    if aid >= 0:
        a = actors_of.get((r.drive, r.episode, r.frame), empty)
        seen = a[(a.visible >= VISIBLE_MIN) & (a.visible_px >= VISIBLE_PX_MIN)] if len(a) else a
        seen = seen[seen.actor == aid] if len(seen) else seen
        if len(seen):
            b = seen.iloc[0]
            box = (float(b.x0), float(b.y0), float(b.x1), float(b.y1))
    elif cf.cause == "red_light":
        # The light stays as it was (another cause was removed), so the row's head box holds:
        # a red-light answer points at the head wherever the frame shows it whole.
        view = light_view(r)
        box = view["box"] if view is not None else None
    elif at_light and cf.cause == "none":
        box = green_light_box(scene_graph(r, empty), switched=cf.removed == "red_light")
    return SceneQA(_pick("cause", key, False), CAUSE_ANSWER[cf.cause], "cause", cf.cause, aid,
                   box, sub="cause")
