"""Training VQA models on cached image features, with a validation split of whole segments,
early stopping and temperature scaling, into a self-describing checkpoint
(`vqa.checkpoint`). The configs and each model kind's defaults are `vqa.recipes`.
"""

from __future__ import annotations

import json
import math
import os
import random
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from tqdm import tqdm

from whydrive.config import from_dict, to_dict
from whydrive.vqa.answer_types import training_answer_types
from whydrive.vqa.checkpoint import (
    CHECKPOINT_FILE,
    CHECKPOINT_FORMAT,
    CHECKPOINT_VERSION,
    Ensemble,
    build_model,
    load_checkpoint,
)
from whydrive.vqa.data import FeatureCache, Item, Vocabulary, mirror_text, read_split
from whydrive.vqa.encoders import SentenceEmbeddings, load_rgb
from whydrive.vqa.grounding import GridGeometry, cell_targets
from whydrive.vqa.models import ModelConfig
from whydrive.vqa.onnx_encoder import make_runtime_image_encoder
from whydrive.vqa.recipes import (
    SELECT_SCORES,
    TrainConfig,
    dataset_info,
    dataset_prev_offset,
    dataset_world,
)
from whydrive.vqa.refusal import training_refusal


def split_segments(items: list[Item], fraction: float, seed: int) -> tuple[list, list]:
    """(train, val) by whole segments, stratified by category."""
    rng = random.Random(seed)
    by_cat: dict[str, list[str]] = {}
    for it in items:
        segs = by_cat.setdefault(it.category, [])
        if it.segment not in segs:
            segs.append(it.segment)
    val_segs = set()
    for _cat, segs in sorted(by_cat.items()):
        segs = sorted(segs)
        rng.shuffle(segs)
        n = round(len(segs) * fraction)
        if fraction > 0 and len(segs) >= 2:
            n = max(1, n)
        val_segs.update(segs[:n])
    return ([it for it in items if it.segment not in val_segs],
            [it for it in items if it.segment in val_segs])


@dataclass(frozen=True)
class Example:
    """An item as the model sees it, possibly mirrored."""

    image: str
    prev: str
    question: str
    answer: str
    category: str
    box: tuple[float, float, float, float] | None = None
    mirrored: bool = False


def augmented(e: Example, variant: int, crop: bool, style: str = "basic") -> Example:
    """`e` with its frame and previous frame under augmentation `variant` (0: `e`)."""
    if variant == 0:
        return e
    from whydrive.vqa.augment import augment_key

    return replace(e, image=augment_key(variant, e.image, e.image, crop, style),
                   prev=augment_key(variant, e.image, e.prev, crop, style))


def examples(items: list[Item], mirror: bool) -> list[Example]:
    from whydrive.world.maneuver import Maneuver

    out = [Example(i.image, i.prev_image, i.question, i.answer, i.category, i.box)
           for i in items]
    if mirror:
        out += [Example("mirror:" + i.image, "mirror:" + i.prev_image, mirror_text(i.question),
                        mirror_text(i.answer), Maneuver(i.category).mirrored().value, i.box,
                        True)
                for i in items]
    return out


class Batcher:
    """Turns examples into model inputs from the feature cache."""

    def __init__(self, cfg: ModelConfig, cache: FeatureCache, vocab: Vocabulary,
                 answers: list[str], sentences: SentenceEmbeddings | None,
                 geometry: GridGeometry | None = None,
                 objects: dict[str, list] | None = None) -> None:
        self.cfg, self.cache, self.vocab = cfg, cache, vocab
        self.answer_index = {a: i for i, a in enumerate(answers)}
        self.sentences = sentences
        self.geometry = geometry
        self.objects = objects
        """`vqa.density.read_objects`'s table: with it (and a geometry), batches carry
        the density maps' targets."""
        self._targets: dict[tuple, tuple] = {}
        self._density: dict[str, np.ndarray | None] = {}

    def __call__(self, exs: list[Example], by_frame: bool = False) -> dict:
        """`by_frame`: grids once per distinct frame, with `image_index` giving each
        question's (the strong model only; the same answers, less work)."""
        if by_frame and self.cfg.kind == "strong":
            first: dict[tuple[str, str], int] = {}
            index = [first.setdefault((e.image, e.prev), len(first)) for e in exs]
            frames = list(first)
            grid_images = [f[0] for f in frames]
            pooled, grid = self.cache.get(grid_images)
            batch = {"pooled": pooled[index], "grid": grid,
                     "image_index": torch.tensor(index)}
            if self.cfg.reads_prev_frame:
                batch["prev_grid"] = self.cache.get([f[1] for f in frames])[1]
        else:
            grid_images = [e.image for e in exs]
            pooled, grid = self.cache.get(grid_images)
            batch = {"pooled": pooled, "grid": grid}
            if self.cfg.reads_prev_frame:
                batch["prev_grid"] = self.cache.get([e.prev for e in exs])[1]
        qs = [e.question for e in exs]
        batch["tokens"], batch["lengths"] = self.vocab.batch(qs)
        if self.sentences is not None:
            batch["qvec"] = self.sentences(qs)
        batch["target"] = torch.tensor([self.answer_index.get(e.answer, -100) for e in exs])
        if self.cfg.grounding and self.geometry is not None:
            ts = [self._box_targets(e.box, e.mirrored) for e in exs]
            batch["has_box"] = torch.tensor([t is not None for t in ts], dtype=torch.float32)
            cells = self.geometry.grid_hw[0] * self.geometry.grid_hw[1]
            zero = (np.zeros(cells, np.float32), np.zeros((cells, 4), np.float32))
            batch["ground_target"] = torch.from_numpy(np.stack([(t or zero)[0] for t in ts]))
            batch["box_target"] = torch.from_numpy(np.stack([(t or zero)[1] for t in ts]))
        if self.cfg.object_density and self.objects is not None and self.geometry is not None:
            from whydrive.vqa.density import DENSITY_KINDS

            ds = [self._density_target(k) for k in grid_images]
            blank = np.zeros((len(DENSITY_KINDS), np.prod(self.geometry.grid_hw)), np.float32)
            batch["has_density"] = torch.tensor([d is not None for d in ds], dtype=torch.float32)
            batch["density_target"] = torch.from_numpy(
                np.stack([blank if d is None else d for d in ds]))
        return batch

    def _density_target(self, key: str) -> np.ndarray | None:
        """The density maps' target of a grid's image key ('mirror:' flipped); None where
        the dataset lists no objects for it (counterfactual frames) or the frame is an
        augmented crop (its boxes no longer hold)."""
        if key not in self._density:
            from whydrive.vqa.augment import parse_key
            from whydrive.vqa.density import density_target

            aug = parse_key(key)
            image, crop = (key, False) if aug is None else (aug[3], aug[1])
            mirrored = image.startswith("mirror:")
            objs = self.objects.get(image.removeprefix("mirror:"))
            self._density[key] = None if objs is None or crop else \
                density_target(objs, self.geometry, mirrored)
        return self._density[key]

    def _box_targets(self, box, mirrored: bool):
        if box is None:
            return None
        key = (box, mirrored)
        if key not in self._targets:
            if mirrored:
                w = self.geometry.frame_hw[1]
                box = (w - box[2], box[1], w - box[0], box[3])
            g = self.geometry.to_grid(box)
            self._targets[key] = None if g is None else cell_targets(g, self.geometry.grid_hw)
        return self._targets[key]


def _logits(model: nn.Module, batcher: Batcher, exs: list[Example], bs: int = 256,
            by_frame: bool = False):
    model.eval()
    outs, targets = [], []
    with torch.no_grad():
        for i in range(0, len(exs), bs):
            b = batcher(exs[i:i + bs], by_frame=by_frame)
            outs.append(model(b))
            targets.append(b["target"])
    return torch.cat(outs), torch.cat(targets)


def fit_temperature(logits: torch.Tensor, targets: torch.Tensor) -> float:
    """Temperature scaling (Guo et al. 2017) on held-out logits, for calibrated softmax."""
    mask = targets >= 0
    if mask.sum() < 5:
        return 1.0
    lg, tg = logits[mask], targets[mask]
    best_t, best_nll = 1.0, float("inf")
    for t in np.exp(np.linspace(math.log(0.05), math.log(10.0), 120)):
        nll = F.cross_entropy(lg / float(t), tg).item()
        if nll < best_nll:
            best_t, best_nll = float(t), nll
    return best_t


def _swap_images(batch: dict, share: float) -> None:
    """Give a `share` of the batch another example's image features, in place."""
    n = batch["target"].shape[0]
    swap = torch.rand(n) < share
    other = torch.randperm(n)
    # Grounding targets belong to the image: they move with it.
    keys = ("pooled", "grid", "prev_grid", "ground_target", "box_target", "has_density",
            "density_target")
    if "image_index" in batch:  # grids are per frame: swap the questions' frame indices
        keys = ("pooled", "image_index", "ground_target", "box_target")
    for key in keys:
        if key in batch:
            batch[key] = torch.where(swap.view(-1, *[1] * (batch[key].dim() - 1)),
                                     batch[key][other], batch[key])


def _loss(model: nn.Module, b: dict, tcfg: TrainConfig) -> torch.Tensor:
    """The answer's cross-entropy; with grounding also the pointer's cross-entropy against
    the box's cell shares, the box regression (smooth L1) in every cell the box covers and
    the objectness (whether the answer is about an object); with object density also the
    density maps' (`_density_loss`)."""
    grounded = model.cfg.grounding and "has_box" in b
    if not model.cfg.use_image or not (grounded or "has_density" in b):
        return F.cross_entropy(model(b), b["target"], ignore_index=-100)
    out = model.outputs(b)
    loss = F.cross_entropy(out["logits"], b["target"], ignore_index=-100)
    if "has_density" in b:
        loss = loss + tcfg.density_weight * _density_loss(out["density"], b)
    if not grounded:
        return loss
    loss = loss + tcfg.objectness_weight * F.binary_cross_entropy_with_logits(
        out["objectness"], b["has_box"])
    m = b["has_box"] > 0
    if m.any():
        w = b["ground_target"][m]
        point = -(w * F.log_softmax(out["ground"][m], dim=1)).sum(1).mean()
        l1 = F.smooth_l1_loss(out["box"][m], b["box_target"][m], reduction="none").sum(2)
        cover = (w > 0).float()
        box = ((cover * l1).sum(1) / cover.sum(1).clamp_min(1.0)).mean()
        loss = loss + tcfg.point_weight * point + tcfg.box_weight * box
    return loss


def _density_loss(density: torch.Tensor, b: dict) -> torch.Tensor:
    """`vqa.density.density_loss` over the grids with objects listed."""
    from whydrive.vqa.density import density_loss

    m = b["has_density"] > 0
    return density_loss(density[m], b["density_target"][m]) if m.any() else density.sum() * 0.0


def _fit(model: nn.Module, batcher: Batcher, train_ex: list[Example], val_ex: list[Example],
         tcfg: TrainConfig, seed: int, desc: str, progress: bool
         ) -> tuple[nn.Module, list[dict], int, dict | None]:
    """Train one model in place; returns it (at its best validation epoch), its history,
    that epoch (-1: the `--init` start) and the start's validation scores (None without
    `--init`)."""
    opt = torch.optim.Adam(model.parameters(), lr=tcfg.lr, weight_decay=tcfg.weight_decay)
    rng = random.Random(seed)
    def score(lg: torch.Tensor, tg: torch.Tensor) -> tuple[float, float]:
        """(validation loss, validation accuracy over the questions with an answer)."""
        asked = tg != -100
        return (F.cross_entropy(lg, tg, ignore_index=-100).item(),
                (lg[asked].argmax(1) == tg[asked]).float().mean().item())

    def worse(row: dict) -> float:  # lower is better
        # Without validation questions the training loss stands in, whatever `select` says.
        return row["val_loss"] if tcfg.select == "loss" or not val_ex else -row["val_accuracy"]

    best = {"score": float("inf"), "epoch": -1, "state": None}
    start = None
    if tcfg.init and val_ex:
        # Fine-tuning: the start is a candidate too, so that training never leaves a model
        # worse on validation than the one it began from.
        loss, acc = score(*_logits(model, batcher, val_ex, by_frame=tcfg.group_by_frame))
        best = {"score": worse({"val_loss": loss, "val_accuracy": acc}), "epoch": -1,
                "state": {k: v.clone() for k, v in model.state_dict().items()}}
        start = {"val_loss": loss, "val_accuracy": acc}
    history = []
    groups: dict[str, list[int]] = {}
    for k, e in enumerate(train_ex):
        groups.setdefault(e.image, []).append(k)
    bar = tqdm(range(tcfg.epochs), desc=desc, disable=not progress)
    for epoch in bar:
        model.train()
        order: list[int] = []
        while len(order) < max(len(train_ex), tcfg.min_steps_per_epoch * tcfg.batch_size):
            if tcfg.group_by_frame:
                frames = list(groups)
                rng.shuffle(frames)
                chunk = [k for f in frames for k in groups[f]]
            else:
                chunk = list(range(len(train_ex)))
                rng.shuffle(chunk)
            order += chunk
        total, n = 0.0, 0
        # One version of each frame this epoch, for all its questions.
        version = ({f: rng.randrange(tcfg.augment + 1) for f in groups} if tcfg.augment
                   else None)
        crop = not batcher.cfg.grounding
        for i in range(0, len(order), tcfg.batch_size):
            exs = [train_ex[k] for k in order[i:i + tcfg.batch_size]]
            if version is not None:
                exs = [augmented(e, version[e.image], crop, tcfg.augment_style)
                       for e in exs]
            b = batcher(exs, by_frame=tcfg.group_by_frame)
            if tcfg.image_swap > 0:
                _swap_images(b, tcfg.image_swap)
            loss = _loss(model, b, tcfg)
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += loss.item() * len(b["target"])
            n += len(b["target"])
        row = {"epoch": epoch, "train_loss": total / max(n, 1)}
        if val_ex:
            row["val_loss"], row["val_accuracy"] = score(
                *_logits(model, batcher, val_ex, by_frame=tcfg.group_by_frame))
        else:
            row["val_loss"] = row["train_loss"]
        history.append(row)
        bar.set_postfix(loss=f"{row['train_loss']:.3f}", val=f"{row['val_loss']:.3f}",
                        acc=f"{row.get('val_accuracy', float('nan')):.3f}")
        if worse(row) < best["score"] - 1e-5:
            best = {"score": worse(row), "epoch": epoch,
                    "state": {k: v.clone() for k, v in model.state_dict().items()}}
            if val_ex and row["val_loss"] < tcfg.converged_loss:
                break
        elif epoch - best["epoch"] >= tcfg.patience:
            break
    if best["state"] is not None:  # (None: no epoch at all)
        model.load_state_dict(best["state"])
    return model, history, best["epoch"], start


def train_vqa(data: str | Path, out: str | Path, mcfg: ModelConfig, tcfg: TrainConfig,
              progress: bool = True, save: bool = True) -> dict:
    """Train one model (or `tcfg.members` of them, answering together); returns the
    checkpoint dict (also saved to `out/model.pt`). With several members `history` and
    `best_epoch` are lists, one entry per member.

    Same seed and data give the same weights, bit for bit (a test checks): initialisation,
    shuffling, dropout and the image swap all draw from the seeded generators, and the heads
    learn on one thread."""
    if tcfg.members < 1:
        raise ValueError(f"members is {tcfg.members}, expected at least 1")
    if tcfg.select not in SELECT_SCORES:
        raise ValueError(f"select is {tcfg.select!r}, expected one of {SELECT_SCORES}")
    if not isinstance(tcfg.augment, int) or tcfg.augment < 0:
        raise ValueError(f"augment is {tcfg.augment!r}, expected a whole number of 0 or more")
    from whydrive.vqa.augment import STYLES

    if tcfg.augment_style not in STYLES:
        raise ValueError(f"augment_style is {tcfg.augment_style!r}, expected one of "
                         f"{', '.join(STYLES)}")
    return _train_vqa(Path(data), Path(out), mcfg, tcfg, progress, save)


def _train_vqa(data: Path, out: Path, mcfg: ModelConfig, tcfg: TrainConfig, progress: bool,
               save: bool) -> dict:
    torch.manual_seed(tcfg.seed)
    random.seed(tcfg.seed)
    np.random.seed(tcfg.seed)
    items = read_split(data, tcfg.split)
    answers = json.loads((data / "answers.json").read_text())
    start_model, start = load_checkpoint(tcfg.init) if tcfg.init else (None, None)
    # Fine-tuning keeps the checkpoint's words (new ones read as unknown), so that its
    # embeddings still mean what they meant.
    vocab = (Vocabulary.from_tokens(start["vocab"]) if start is not None
             else Vocabulary.from_questions([i.question for i in items]))
    # Features are cached once through ONNX Runtime where it runs (about 3x faster on two
    # cores; equal to torch's within 2e-5, far below the cache's float16 rounding).
    encoder = make_runtime_image_encoder(mcfg.image_encoder, mcfg.input_hw, mcfg.vgg_weights,
                                         mcfg.crop_top)
    cache = FeatureCache(data, encoder)
    mirror = mcfg.kind == "strong" and mcfg.mirror_augment
    train_items, val_items = split_segments(items, tcfg.val_fraction, tcfg.seed)
    train_ex, val_ex = examples(train_items, mirror), examples(val_items, False)
    need = {e.image for e in train_ex + val_ex}
    if mcfg.reads_prev_frame:
        need |= {e.prev for e in train_ex + val_ex}
    for v in range(1, tcfg.augment + 1):
        for e in train_ex:
            a = augmented(e, v, not mcfg.grounding, tcfg.augment_style)
            need.add(a.image)
            if mcfg.reads_prev_frame:
                need.add(a.prev)
    cache.ensure(sorted(need), progress=progress)
    grid_hw = cache.grid_hw
    sentences = SentenceEmbeddings() if mcfg.kind == "strong" else None
    frame_hw = tuple(load_rgb(data / items[0].image).shape[:2])
    geometry = (GridGeometry(frame_hw, mcfg.crop_top, mcfg.pointer_hw(grid_hw))
                if mcfg.grounding or mcfg.object_density else None)
    if mcfg.grounding and not any(i.box for i in items):
        raise ValueError(f"{data / (tcfg.split + '.csv')}: no row has a Box; a grounding "
                         f"model needs a scene dataset (`dataset build --protocol scene`)")
    objects = None
    if mcfg.object_density:
        from whydrive.vqa.density import read_objects

        objects = read_objects(data)
    batcher = Batcher(mcfg, cache, vocab, answers, sentences, geometry, objects)
    starts = (_init_weights(start_model, start, tcfg.init, mcfg, answers, data)
              if start else None)
    fitted = []
    for k in range(tcfg.members):
        if k:
            torch.manual_seed(tcfg.seed + k)
        model = build_model(mcfg, encoder.channels, grid_hw, vocab, len(answers))
        if starts is not None:
            try:
                model.load_state_dict(starts[k % len(starts)])
            except RuntimeError as e:
                raise ValueError(f"{tcfg.init}: its weights do not fit a model for {data} "
                                 f"({str(e).splitlines()[0]})") from None
        desc = f"train {mcfg.kind}" + (f" {k + 1}/{tcfg.members}" if tcfg.members > 1 else "")
        # Heads learn on one thread: reductions split over threads round differently, so
        # one thread gives the same weights on any machine whatever its core count; and on
        # two shared cores a second OpenMP thread made each step 7-10x slower, not faster
        # (it spin-waits for a descheduled sibling).
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            fitted.append(_fit(model, batcher, train_ex, val_ex, tcfg, tcfg.seed + k, desc,
                               progress))
        finally:
            torch.set_num_threads(threads)
    start_scores = [f[3] for f in fitted if f[3] is not None]
    if tcfg.members == 1:
        model, history, best_epoch, _ = fitted[0]
    else:
        model = Ensemble([f[0] for f in fitted])
        history, best_epoch = [f[1] for f in fitted], [f[2] for f in fitted]
    # Weights are stored in float16 (half the size; the committed explainer must stay small).
    # Rounding them before calibration makes the saved model exactly the evaluated one.
    with torch.no_grad():
        for t in [*model.parameters(), *model.buffers()]:
            if t.is_floating_point():
                t.copy_(t.half().float())
    temperature = fit_temperature(*_logits(model, batcher, val_ex,
                                           by_frame=tcfg.group_by_frame)) if val_ex else 1.0
    ckpt = {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION,
            "model_config": to_dict(mcfg), "train_config": to_dict(tcfg),
            "seed": tcfg.seed, "vocab": vocab.tokens, "answers": answers,
            "image_channels": encoder.channels, "grid_hw": list(grid_hw),
            "temperature": temperature,
            "state_dict": {k: v.half() if v.is_floating_point() else v
                           for k, v in model.state_dict().items()},
            "weights_dtype": "float16",
            "history": history, "best_epoch": best_epoch, "members": tcfg.members,
            # What the --init start scored on this validation split before any epoch.
            **({"start_scores": start_scores if tcfg.members > 1 else start_scores[0]}
               if start_scores else {}),
            "dataset": str(data), "prev_offset_s": dataset_prev_offset(data),
            "frame_hw": list(frame_hw), "refusal": training_refusal(items, answers, sentences),
            "answer_types": training_answer_types(items, answers, sentences),
            "protocol": dataset_info(data).get("protocol"), "world": dataset_world(data),
            "train_items": len(train_items), "val_items": len(val_items)}
    if save:
        out.mkdir(parents=True, exist_ok=True)
        tmp = out / (CHECKPOINT_FILE + ".tmp")
        torch.save(ckpt, tmp)
        os.replace(tmp, out / CHECKPOINT_FILE)
        (out / "config.json").write_text(json.dumps(
            {k: ckpt[k] for k in ("format", "version", "model_config", "train_config", "seed",
                                  "temperature", "best_epoch", "members", "dataset",
                                  "prev_offset_s", "history", "start_scores") if k in ckpt},
            indent=1))
    return ckpt


def _init_weights(model: nn.Module, ckpt: dict, init: str, mcfg: ModelConfig,
                  answers: list[str], data: Path) -> list[dict[str, torch.Tensor]]:
    """Each member's weights of the checkpoint (`model`, `ckpt`) loaded from `init`
    (`TrainConfig.init`), checked against the model to train."""
    if from_dict(ModelConfig, ckpt["model_config"]) != mcfg:
        raise ValueError(f"{init}: its model config differs from the one to train; train "
                         f"with the checkpoint's own (`vqa crossval --init` takes it)")
    if ckpt["answers"] != answers:
        raise ValueError(f"{init}: its answers are not {data / 'answers.json'}'s, in the same "
                         f"order; expected a checkpoint trained on the same answer set")
    members = model.members if isinstance(model, Ensemble) else [model]
    return [m.state_dict() for m in members]


