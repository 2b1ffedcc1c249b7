"""Building datasets from drive logs: segment, check safety, sample, split, ask.

A maneuver segment is a run of consecutive frames of one episode with one maneuver. It is
safe when the episode did not end in a road departure or collision during it or within
`safety_margin_s` after it (paper, section 2: "only from stretches where the car followed
its route without lane departure or collision"). A departure ends an episode, so every
frame before that margin was driven inside the lane.

`size="paper"` gives the paper's split (PAPER.md s.2): train 5 segments x 10 consecutive
frames per category from the training town (250 frames); test 20 frames per category, half
from training-town episodes never used for training and half from town02 (100 frames).
Any other size N keeps categories balanced: N/5 frames per category, 80% train.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from whydrive.config import to_dict
from whydrive.dataset.layout import Sample, write_dataset
from whydrive.dataset.protocols import PROTOCOLS, all_answers, questions_for
from whydrive.drivelog.reader import DriveLog
from whydrive.world.maneuver import MANEUVERS, Maneuver

PAPER_TRAIN_SEGMENTS = 5
PAPER_SEGMENT_FRAMES = 10
PAPER_TEST_PER_CATEGORY = 20
PREV_OFFSET_S = 0.1
"""What a model whose dataset does not say how far back its previous frames are (the
imported VQA-AD frames, datasets built before the offset was recorded) is given live."""
BUILD_PREV_OFFSET_S = 0.3
"""Default of `BuildConfig.prev_offset_s` (issue 7's faithful recipe): 0.3 s back, at the
agent's speeds, shows the road the car is on now from 3-5 m behind, which the camera (road
visible from 2 m ahead) cannot see in the current frame; 0.1 s agreed with the agent's own
drives on 0.940 of frames, 0.3 s on 0.952 (same model otherwise)."""
BOUNDARY_EXTRA = 0.4
"""Default of `BuildConfig.boundary_extra` (issue 6/7's recipe)."""


def prev_offset_frames(fps: float, offset_s: float = PREV_OFFSET_S) -> int:
    """Frames back to the previous frame at `fps` (at least one)."""
    return max(1, round(offset_s * fps))


@dataclass(frozen=True)
class BuildConfig:
    protocol: str = "paper"
    size: str = "paper"
    """"paper" or a total number of frames."""
    seed: int = 0
    safety_margin_s: float = 2.0
    boundary_margin_s: float = 0.15
    """Frames this close to a segment's first or last frame are not sampled: there the
    maneuver changes under a nearly identical view."""
    train_town: str = "town01"
    test_towns: tuple[str, ...] = ("town02",)
    """Towns whose frames only ever go to the test split."""
    test_episode_fraction: float = 0.2
    """Share of training-town episodes held out for the test split."""
    paraphrase: bool = True
    """Also write `test_paraphrase`: the test frames asked with held-out templates."""
    boundary_extra: float = BOUNDARY_EXTRA
    """Extra training frames per category (as a share of its training frames) drawn from
    within `boundary_zone_s` of a segment's ends, the margin included. Uniform sampling
    almost never picks the last half second of a long straight before a curve, yet that is
    where a live explainer is most often wrong (the agent steers before the lane bends).
    They are drawn after every other frame, so the rest of the dataset is unchanged; test
    splits never get them. Not used by `size="paper"` (the paper's split is kept exact)."""
    boundary_zone_s: float = 0.5
    counterfactual: int = 0
    """Scene protocol only: this many training frames whose cause is an actor or a red light
    are added again, re-rendered without that cause and asked why the car acts as it does
    (`dataset.scene_counterfactual`)."""
    counterfactual_rounds: int = 4
    """Counterfactual frames are drawn in up to this many rounds, each cause short of its
    even share (most red lights drop out: the light's head above the frame) drawing again
    from its unused candidates (`dataset.scene_counterfactual.draw`); 1 draws once."""
    train_majority_slack: float = 0.05
    """Scene protocol only: how far above 1/k (k answers) a training family's majority share
    may rise. Each family is balanced by taking at most as many questions as keep its
    majority within this of even, so a rare answer (amber lights) caps the whole family;
    a larger slack keeps more of the common answers for training. Test splits keep 0.05."""
    train_cause_frame_share: float = 0.4
    """Scene protocol only: share of the training split's frames drawn from those that ask
    for a cause (`dataset.scene_build.CAUSE_FRAME_SHARE`, which the test split keeps). More
    of them give the cause family the real frames to even out many counterfactual ones."""
    balance_counterfactual: bool = False
    """Scene protocol only: the training cause family's size is chosen with the
    counterfactual frames' answers counted in (`scene_build._budget_over`), so that their
    "nothing" cannot stay its majority; off, it is chosen from the real frames alone and the
    counterfactual answers are filled around (the committed datasets' build)."""
    nothing_points_at_light: bool = False
    """Scene protocol only: the training split's "nothing is in its way" cause and premise
    answers, counterfactual frames' among them, point at the ego's light head where it is
    seen whole and green (a red light removed by the intervention is that head switched
    green). Off, a "nothing" answer has no box, as in the committed datasets; test splits
    keep none either way, so they are the same split with it or without."""
    prev_offset_s: float = BUILD_PREV_OFFSET_S
    """The previous frame kept beside each sample is this much earlier, whatever the drive's
    frame rate. The strong model reads the car's motion from the two frames; a model trained
    on a dataset is given the same offset live (the checkpoint records it)."""


def load_frames(drives: list[str | Path]) -> tuple[pd.DataFrame, list[dict]]:
    parts, sources = [], []
    for i, d in enumerate(drives):
        log = DriveLog(d)
        df = log.frames()
        if df.empty:
            continue
        df["drive"] = i
        df["source"] = [log.frame_ref(p) for p in df["image"]]
        parts.append(df)
        sources.append({"path": str(Path(d)), "town": log.town, "seed": log.info["seed"],
                        "driver": log.info["driver"], "episodes": len(log.episodes),
                        "fps": log.fps, "index": i,
                        "far_signals": bool((log.info.get("config") or {}).get("far_signals"))})
    if not parts:
        raise ValueError("no finished episodes in the given drives")
    return pd.concat(parts, ignore_index=True), sources


def segments(frames: pd.DataFrame, margin_s: float, boundary_s: float = 0.0) -> pd.DataFrame:
    """Label every frame with its segment id, whether that segment is safe, and whether the
    frame lies inside it (at least `boundary_s` from its ends)."""
    df = frames.sort_values(["drive", "episode", "frame"]).reset_index(drop=True)
    new = ((df["maneuver"] != df["maneuver"].shift()) | (df["episode"] != df["episode"].shift())
           | (df["drive"] != df["drive"].shift()))
    df["segment_index"] = new.cumsum() - 1
    end_t = df.groupby(["drive", "episode"])["t_s"].transform("max")
    bad_end = df["outcome"].isin(["departure", "collision"])
    seg = df.groupby("segment_index")
    seg_last_t = seg["t_s"].transform("max")
    near_bad = bad_end & (seg_last_t > end_t - margin_s)
    seg_first_t = seg["t_s"].transform("min")
    df["safe"] = ~near_bad
    df["edge_s"] = np.minimum(df["t_s"] - seg_first_t, seg_last_t - df["t_s"])
    df["inside"] = df["edge_s"] >= boundary_s - 1e-9
    df["segment"] = [f"{t}-d{d}-e{e}-s{s}" for t, d, e, s in
                     zip(df["town"], df["drive"], df["episode"], df["segment_index"],
                         strict=True)]
    return df


def _split_episodes(df: pd.DataFrame, cfg: BuildConfig, rng: np.random.Generator) -> pd.Series:
    """'train', 'test' or 'none' per frame, by whole episodes."""
    pool = pd.Series("none", index=df.index)
    eps = df[["town", "drive", "episode"]].drop_duplicates()
    for town, group in eps.groupby("town"):
        keys = list(zip(group["drive"], group["episode"], strict=True))
        if town in cfg.test_towns:
            chosen_test = set(keys)
        elif town == cfg.train_town or not cfg.test_towns:
            chosen_test = _choose_test_episodes(df[df["safe"] & (df["town"] == town)], keys,
                                                cfg.test_episode_fraction, rng)
        else:
            chosen_test = set()
        mask = df["town"] == town
        is_test = [(d, e) in chosen_test for d, e in zip(df.loc[mask, "drive"],
                                                          df.loc[mask, "episode"], strict=True)]
        pool.loc[mask] = np.where(is_test, "test", "train" if town not in cfg.test_towns
                                  else "none")
    return pool


def _choose_test_episodes(safe: pd.DataFrame, keys: list, fraction: float,
                          rng: np.random.Generator) -> set:
    """A seeded `fraction` of the episodes, grown until every maneuver that the town's
    episodes have appears in the test episodes too (so both splits cover every category)."""
    if len(keys) < 2:
        return set()
    cats_of = {k: set() for k in keys}
    for d, e, m in zip(safe["drive"], safe["episode"], safe["maneuver"], strict=True):
        cats_of[(d, e)].add(m)
    order = [keys[i] for i in rng.permutation(len(keys))]
    n_test = max(1, round(len(keys) * fraction))
    test = set(order[:n_test])
    def train_keeps(k) -> bool:
        rest = [t for t in keys if t not in test and t != k]
        return all(any(c in cats_of[t] for t in rest) for c in cats_of[k])

    for k in order[n_test:]:
        have = set().union(*(cats_of[t] for t in test))
        if cats_of[k] - have and train_keeps(k):
            test.add(k)
    return test


def _sample_uniform(cands: pd.DataFrame, n: int, rng: np.random.Generator, what: str
                    ) -> pd.DataFrame:
    if len(cands) < n:
        raise ValueError(f"only {len(cands)} safe frames for {what}, {n} needed: record more "
                         f"routes")
    idx = np.sort(rng.choice(len(cands), size=n, replace=False))
    return cands.iloc[idx]


def select_frames(df: pd.DataFrame, cfg: BuildConfig) -> pd.DataFrame:
    rng = np.random.default_rng(cfg.seed)
    df = df.copy()
    df["pool"] = _split_episodes(df, cfg, rng)
    safe = df[df["safe"] & df["inside"]]
    picked = []
    if cfg.size == "paper":
        for m in MANEUVERS:
            train = safe[(safe["pool"] == "train") & (safe["town"] == cfg.train_town)
                         & (safe["maneuver"] == m.value)]
            lengths = train.groupby("segment").size()
            long_enough = [s for s in lengths.index if lengths[s] >= PAPER_SEGMENT_FRAMES]
            if len(long_enough) < PAPER_TRAIN_SEGMENTS:
                raise ValueError(f"only {len(long_enough)} safe {m.value} segments of "
                                 f"{PAPER_SEGMENT_FRAMES}+ frames in {cfg.train_town}, "
                                 f"{PAPER_TRAIN_SEGMENTS} needed: record more routes")
            # Prefer segments of different episodes, as the paper's come from one long drive.
            order = [long_enough[i] for i in rng.permutation(len(long_enough))]
            first_of_episode, rest, seen = [], [], set()
            for s in order:
                ep = s.rsplit("-s", 1)[0]
                (rest if ep in seen else first_of_episode).append(s)
                seen.add(ep)
            for s in (first_of_episode + rest)[:PAPER_TRAIN_SEGMENTS]:
                rows = train[train["segment"] == s]
                start = int(rng.integers(0, len(rows) - PAPER_SEGMENT_FRAMES + 1))
                picked.append(rows.iloc[start:start + PAPER_SEGMENT_FRAMES].assign(split="train"))
            towns = [cfg.train_town, *cfg.test_towns]
            per_town = _even(PAPER_TEST_PER_CATEGORY, len(towns))
            for town, n in zip(towns, per_town, strict=True):
                cands = safe[(safe["pool"] == "test") & (safe["town"] == town)
                             & (safe["maneuver"] == m.value)]
                picked.append(_sample_uniform(cands, n, rng, f"{m.value} test frames in "
                                                             f"{town}").assign(split="test"))
    else:
        try:
            total = int(cfg.size)
        except ValueError:
            raise ValueError(f"size is {cfg.size!r}, expected 'paper' or a number") from None
        per_cat = total // len(MANEUVERS)
        n_train = round(per_cat * (1 - cfg.test_episode_fraction))
        test_towns = sorted({cfg.train_town, *cfg.test_towns} & set(safe["town"]))
        for m in MANEUVERS:
            cands = safe[(safe["pool"] == "train") & (safe["maneuver"] == m.value)]
            picked.append(_sample_uniform(cands, n_train, rng, f"{m.value} train frames")
                          .assign(split="train"))
            for town, n in zip(test_towns, _even(per_cat - n_train, len(test_towns)),
                               strict=True):
                cands = safe[(safe["pool"] == "test") & (safe["town"] == town)
                             & (safe["maneuver"] == m.value)]
                picked.append(_sample_uniform(cands, n, rng, f"{m.value} test frames in "
                                                             f"{town}").assign(split="test"))
        if cfg.boundary_extra > 0:
            taken = set(pd.concat(picked)["segment"] + ":" +
                        pd.concat(picked)["frame"].astype(str))
            near = df[df["safe"] & (df["pool"] == "train") & (df["edge_s"] < cfg.boundary_zone_s)]
            near = near[~(near["segment"] + ":" + near["frame"].astype(str)).isin(taken)]
            for m in MANEUVERS:
                cands = near[near["maneuver"] == m.value]
                picked.append(_sample_uniform(cands, round(n_train * cfg.boundary_extra), rng,
                                              f"{m.value} boundary train frames")
                              .assign(split="train", extra=True))
    out = pd.concat(picked, ignore_index=True)
    out["extra"] = out["extra"].fillna(False).astype(bool) if "extra" in out else False
    return out


def _even(n: int, k: int) -> list[int]:
    return [n // k + (1 if i < n % k else 0) for i in range(k)]


def build_dataset(drives: list[str | Path], out: str | Path, cfg: BuildConfig) -> dict:
    """Build a dataset from drive logs; returns the dataset card (counts)."""
    if cfg.protocol == "scene":
        from whydrive.dataset.scene_build import build_scene_dataset

        return build_scene_dataset(drives, out, cfg)
    if cfg.protocol not in PROTOCOLS:
        raise ValueError(f"protocol is {cfg.protocol!r}, expected one of "
                         f"{', '.join(PROTOCOLS)} or scene")
    frames, sources = load_frames(drives)
    chosen = select_frames(segments(frames, cfg.safety_margin_s, cfg.boundary_margin_s), cfg)
    samples = []
    # (split, paraphrased, boundary extras): the extras come last so that every other
    # frame keeps its key, hence its question templates, whether or not they are asked for.
    splits = [("train", False, False), ("test", False, False)] + (
        [("test_paraphrase", True, False)] if cfg.paraphrase else []) + [("train", False, True)]
    if "extra" not in chosen:
        chosen["extra"] = False
    source_of = {(d, e, f): src for d, e, f, src in
                 zip(frames["drive"], frames["episode"], frames["frame"], frames["source"],
                     strict=True)}
    fps_of = {src["index"]: src["fps"] for src in sources}
    key = 0
    for split, paraphrase, extra in splits:
        rows = chosen[(chosen["split"] == ("test" if split == "test_paraphrase" else split))
                      & (chosen["extra"] == extra)]
        for r in rows.itertuples():
            m = Maneuver(r.maneuver)
            image = f"images/{r.town}/d{r.drive}_e{r.episode:06d}_{r.frame:06d}.jpg"
            prev = max(0, r.frame - prev_offset_frames(fps_of[r.drive], cfg.prev_offset_s))
            prev_image = f"images/{r.town}/d{r.drive}_e{r.episode:06d}_{prev:06d}.jpg"
            s = Sample(split, Path(r.source), image, r.town, m.value, r.segment, key,
                       Path(source_of[(r.drive, r.episode, prev)]), prev_image)
            samples.append((s, questions_for(cfg.protocol, m, key, paraphrase)))
            key += 1
    info = {"protocol": cfg.protocol, "seed": cfg.seed, "size": cfg.size,
            "prev_offset_s": cfg.prev_offset_s, "config": to_dict(cfg), "sources": sources,
            "label_source": "drive log ground truth (info['maneuver'])"}
    return write_dataset(Path(out), samples, info, all_answers(cfg.protocol))
