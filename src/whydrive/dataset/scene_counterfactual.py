"""Counterfactual training frames for the scene protocol: the cause taken out of the picture.

An explainer that learnt "stopped at a junction: a red light" answers the same when the
light turns green, and so fails the counterfactual check of issue 17 (remove the cause, and
the answer must change). Counterfactual samples (Chen et al. 2020, "Counterfactual Samples
Synthesizing for Robust VQA") teach the difference: a training frame whose cause is an
actor or a red light is added again, re-rendered with that actor removed or that light
green (`vqa.counterfactual`: the drive replayed from its seed, the pose, camera and every
other actor unchanged; a lead car goes with the rest of its queue, a pedestrian with the
others in the path, as the observation loses them), the previous frame too, and asked the
cause question. Its answer is the cause of the car's action in the world without the
hazard, by the same definition as the logged one: the driver's own policy asked again with
the hazard gone from its observation (`vqa.counterfactual.relabelled_cause`), often
"nothing is in its way".

Only the training split gets them, drawn from the frames it keeps; they keep the segment of
the frame they come from, so validation by segment keeps both sides of a pair together.
"""

from __future__ import annotations

import os
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

COUNTERFACTUAL_CAUSES = ("red_light", "lead_car", "pedestrian", "parked_car")


@dataclass(frozen=True)
class CounterfactualFrame:
    row: object
    """The chosen frame's row (a namedtuple of the builder's frame table)."""
    image: str
    prev_image: str
    """Dataset paths (relative to its root) of the re-rendered frame and previous frame."""
    removed: str
    cause: str
    actor_id: int
    also_removed: int = 0
    """Actors taken out with the cause's own (`vqa.counterfactual.whole_hazard`): the rest
    of a lead car's queue, the other pedestrians in the path."""


def eligible(chosen: pd.DataFrame) -> pd.DataFrame:
    """The training frames (`chosen`: those the dataset keeps) whose cause an intervention
    can take away."""
    return chosen[(chosen["split"] == "train") & chosen["cause_asked"].astype(bool)
                  & chosen["cause"].isin(COUNTERFACTUAL_CAUSES)
                  & (chosen["cause_actor_id"] >= 0)]


def water_fill(budget: int, room: dict[str, float]) -> dict[str, int]:
    """`budget` shared out over the keys as evenly as each key's `room` allows."""
    out, left = {}, budget
    keys = sorted(room, key=lambda k: (room[k], k))
    for n, k in enumerate(keys):
        take = min(left // (len(keys) - n), int(room[k]))
        out[k] = take
        left -= take
    return out


def next_draws(n: int, candidates: dict[str, int], tried: dict[str, int],
               kept: dict[str, int]) -> tuple[dict[str, int], dict[str, int]]:
    """One round of `draw`: how many more candidates each cause draws, and each cause's
    share of the `n` frames. A cause's room is what it has kept plus what its untried
    candidates would give at its survival rate so far (all of them before any is tried);
    the shares fill that room evenly, and a cause short of its share draws enough to fill
    it at that rate. A cause none of whose tried candidates survived draws no more."""
    rate = {c: kept[c] / tried[c] if tried[c] else 1.0 for c in candidates}
    room = {c: kept[c] + rate[c] * (candidates[c] - tried[c]) for c in candidates}
    target = water_fill(n, room)
    draws = {}
    for c in sorted(candidates):
        need = target[c] - kept[c]
        if need > 0 and rate[c] > 0 and tried[c] < candidates[c]:
            draws[c] = min(candidates[c] - tried[c], int(np.ceil(need / rate[c])))
    return draws, target


def draw(chosen: pd.DataFrame, n: int, sources: dict[int, dict], root: Path,
         prev_frames: dict[int, int], rng: np.random.Generator, rounds: int = 4,
         progress: bool = False) -> list[CounterfactualFrame]:
    """Up to `n` counterfactual frames from the training frames `chosen`, as even over the
    causes removed as the drives allow, counted after rendering.

    Many candidates drop out in `render`: at the stop line the ego's light head is above
    the frame, so switching it green changes nothing the camera sees, and 5 of 6 red-light
    frames drawn were left out (111 red lights among 1,188 frames from 2,000 draws).
    So the draw goes in rounds: each cause's share is set from what its candidates can
    still give at the survival rate seen so far, and the causes short of their share draw
    again from their unused candidates. `rounds=1` is a single even draw."""
    ok = eligible(chosen)
    if ok.empty or n <= 0:
        return []
    order = {c: list(rng.permutation(ok.index[ok["cause"] == c].to_numpy()))
             for c in sorted(set(ok["cause"]))}
    tried = dict.fromkeys(order, 0)
    kept: dict[str, list[CounterfactualFrame]] = {c: [] for c in order}
    for _ in range(max(1, rounds)):
        counts = {c: len(v) for c, v in kept.items()}
        draws, target = next_draws(n, {c: len(v) for c, v in order.items()}, tried, counts)
        if not draws:
            break
        picked = ok.loc[[i for c in sorted(draws) for i in
                         order[c][tried[c]:tried[c] + draws[c]]]]
        for c, k in draws.items():
            tried[c] += k
        room_left = {c: target[c] - counts[c] for c in order}
        for f in render(picked, sources, root, prev_frames, progress=progress,
                        limit=room_left, rng=rng):
            kept[f.removed].append(f)
    return [f for c in sorted(kept) for f in kept[c]]


def render(picked: pd.DataFrame, sources: dict[int, dict], root: Path,
           prev_frames: dict[int, int], progress: bool = False,
           limit: dict[str, int] | None = None,
           rng: np.random.Generator | None = None) -> list[CounterfactualFrame]:
    """Replay each picked frame's episode, render it and its previous frame without the
    cause's whole hazard (`vqa.counterfactual.whole_hazard`), write both as JPEGs under
    `root/images` and relabel the cause. Left out: frames whose picture (the frame and its
    previous frame) the intervention leaves unchanged. `sources` and `prev_frames` (frames
    back to the previous frame) by drive index. With `limit`, at most that many frames per
    cause removed are kept, the episodes taken in an order shuffled by `rng` so that no
    drive is cut first."""
    from PIL import Image
    from tqdm import tqdm

    from whydrive.drivelog.drive_config import drive_config_of
    from whydrive.drivelog.reader import DriveLog
    from whydrive.vqa.counterfactual import Intervention, replay_interventions

    out: list[CounterfactualFrame] = []
    groups = list(picked.groupby(["drive", "episode"]))
    if rng is not None:
        groups = [groups[i] for i in rng.permutation(len(groups))]
    left = dict(limit) if limit is not None else None
    for (d, ep), g in tqdm(groups, disable=not progress, desc="counterfactual frames"):
        path = sources[int(d)]["path"]
        quality = drive_config_of(DriveLog(path).info, where=f"{path}: meta config").jpeg_quality
        back = prev_frames[int(d)]
        wanted: dict[int, list] = {}
        asks = []
        for r in g.itertuples():
            iv = Intervention.for_cause(r.cause, int(r.cause_actor_id))
            prev = max(0, int(r.frame) - back)
            for f in (int(r.frame), prev):
                wanted.setdefault(f, [])
                if iv not in wanted[f]:
                    wanted[f].append(iv)
            asks.append((r, iv, prev))
        renders, labels, changed, wholes = {}, {}, {}, {}
        asked = {(int(ep), int(r.frame)) for r, _, _ in asks}
        for res in replay_interventions(path, {int(ep): wanted}, relabel=asked, whole=True):
            # Each frame's picture has the whole hazard taken out (a lead car's queue with
            # it), as the relabelled observation has: the one actor alone would leave the
            # next car of a queue where the observation has none.
            for iv, w in res.wholes.items():
                img = res.variants[w]
                renders[(res.frame, iv)] = img
                wholes[(res.frame, iv)] = w
                labels[(res.frame, iv)] = res.causes.get(iv)
                changed[(res.frame, iv)] = bool((img != res.original).any())
        for r, iv, prev in asks:
            label = labels.get((int(r.frame), iv))
            if label is None or (int(r.frame), iv) not in renders or (prev, iv) not in renders:
                continue
            if not (changed[(int(r.frame), iv)] or changed[(prev, iv)]):
                # The cause is not in the picture (a light's head above the frame at the
                # stop line): the same image would get another answer.
                continue
            if left is not None:
                if left.get(iv.hazard, 0) <= 0:
                    continue
                left[iv.hazard] -= 1
            names = []
            for f in (int(r.frame), prev):
                # The actors taken with it are in the name: a frame and its previous frame
                # can hold different queues.
                more = "".join(f"+{k}" for k in wholes[(f, iv)].also)
                name = (f"images/{r.town}/cf_d{d}_e{int(ep):06d}_{f:06d}_{iv.hazard}"
                        f"{iv.target}{more}.jpg")
                dst = root / name
                if not dst.exists():
                    dst.parent.mkdir(parents=True, exist_ok=True)
                    tmp = dst.with_name(dst.name + ".tmp")
                    Image.fromarray(renders[(f, iv)]).save(tmp, format="JPEG", quality=quality)
                    os.replace(tmp, dst)
                names.append(name)
            out.append(CounterfactualFrame(r, names[0], names[1], iv.hazard, label[0],
                                           label[1], len(wholes[(int(r.frame), iv)].also)))
    return out


def card(frames: list[CounterfactualFrame]) -> dict:
    """What the card says of them: how many, the causes removed, the causes they answer,
    and how many took more than the one actor (the whole hazard)."""
    return {"frames": len(frames),
            "removed": dict(sorted(Counter(f.removed for f in frames).items())),
            "hazard_wider": dict(sorted(Counter(f.removed for f in frames
                                                if f.also_removed).items())),
            "answers": dict(sorted(Counter(f.cause for f in frames).items()))}
