"""Training VQA models on cached image features, with a validation split of whole segments,
early stopping, temperature scaling, and a self-describing checkpoint.

A checkpoint directory holds `model.pt`: weights, both configs, vocabulary, answer list,
temperature, format version, seed and the dataset it was trained on. Loading one that does
not match this code (format, version, config fields, tensor shapes) says so in one sentence.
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
from whydrive.vqa.data import FeatureCache, Item, Vocabulary, mirror_text, read_split
from whydrive.vqa.encoders import SentenceEmbeddings, load_rgb
from whydrive.vqa.grounding import GridGeometry, cell_targets
from whydrive.vqa.models import ModelConfig, PaperVQA, StrongVQA
from whydrive.vqa.onnx_encoder import make_runtime_image_encoder

CHECKPOINT_FORMAT = "whydrive.vqa"
CHECKPOINT_VERSION = 2
"""2: the previous frame is 0.1 s earlier (was 3 frames), `prev_offset` gone."""
CHECKPOINT_FILE = "model.pt"


SELECT_SCORES = ("loss", "accuracy")


@dataclass(frozen=True)
class TrainConfig:
    split: str = "train"
    epochs: int = 60
    batch_size: int = 32
    lr: float = 1e-3
    weight_decay: float = 1e-4
    patience: int = 8
    """Epochs without a better validation score before stopping."""
    select: str = "loss"  # one of SELECT_SCORES
    """The validation score that picks the epoch kept: "loss" (cross-entropy) or "accuracy".
    A scene model's validation loss turns up after its second epoch while its accuracy still
    climbs (temperature scaling, fitted after, restores the calibration loss selection
    guards)."""
    val_fraction: float = 0.2
    """Share of each category's segments held out for validation (whole segments)."""
    converged_loss: float = 2e-3
    """Stop early once the validation loss is below this: nothing is left to learn."""
    min_steps_per_epoch: int = 20
    """Small datasets (the paper's 250 frames) repeat within an epoch to reach this."""
    image_swap: float = 0.0
    """Share of training examples whose image is replaced by another example's (answer
    kept). Under the paper's protocol the question alone fixes the answer, and the image is
    a shortcut the LSTM never has to beat: 250 town01 frames are learnt in a few epochs and
    unseen town02 frames then sway the answer (72/100 without swapping). Swapping makes the
    model learn the question. Leave it at 0 where answers depend on the image."""
    group_by_frame: bool = False
    """Batches hold whole frames' questions (frames shuffled, then all their questions), so
    the strong model computes each frame's features once for all of them: the scene
    protocol asks ~5 questions a frame."""
    point_weight: float = 1.0
    """Grounding models: weight of the pointer's cross-entropy beside the answer's (1)."""
    box_weight: float = 1.0
    """Grounding models: weight of the box regression (smooth L1, grid cells)."""
    objectness_weight: float = 0.2
    """Grounding models: weight of the objectness (is the answer about an object)."""
    members: int = 1
    """Answer heads trained alike from seeds `seed`, `seed + 1`, ...; the model answers with
    their mean probabilities. They share the frozen image features, so each extra member
    costs one more training run but next to nothing per answer."""
    seed: int = 0
    augment: int = 0
    """Augmented versions of each training frame (`whydrive.vqa.augment`: colour jitter,
    a crop unless the model points at boxes, blur, JPEG), each cached like a frame;
    training draws the frame or one of them per frame and epoch. 0: none."""
    init: str | None = None
    """A checkpoint directory to start from (fine-tuning, e.g. a model trained on whydrive's
    frames then on CARLA's): member k starts from its member k (mod its count). It must be
    of the same model config, with the dataset's answers in the same order."""


class Ensemble(nn.Module):
    """Members of one architecture; the output is the log of their mean probabilities, so a
    caller's `softmax(model(batch) / T)` is the (temperature-scaled) averaged answer."""

    def __init__(self, members: list[nn.Module]) -> None:
        super().__init__()
        self.members = nn.ModuleList(members)
        self.cfg = members[0].cfg

    def forward(self, batch: dict) -> torch.Tensor:
        p = torch.stack([torch.softmax(m(batch), dim=1) for m in self.members]).mean(0)
        return torch.log(p.clamp_min(1e-12))

    def outputs(self, batch: dict) -> dict[str, torch.Tensor]:
        """The members' mean: answer probabilities (as `forward`), attention weights,
        pointer heat maps (the log of the mean of their softmaxes), boxes and objectness
        logits (means)."""
        outs = [m.outputs(batch) for m in self.members]
        p = torch.stack([torch.softmax(o["logits"], dim=1) for o in outs]).mean(0)
        res = {"logits": torch.log(p.clamp_min(1e-12))}
        if "attention" in outs[0]:
            res["attention"] = torch.stack([o["attention"] for o in outs]).mean(0)
        if "ground" in outs[0]:
            heat = torch.stack([torch.softmax(o["ground"], dim=1) for o in outs]).mean(0)
            res["ground"] = torch.log(heat.clamp_min(1e-12))
            res["box"] = torch.stack([o["box"] for o in outs]).mean(0)
            res["objectness"] = torch.stack([o["objectness"] for o in outs]).mean(0)
        return res


STRONG_MODEL = {"image_encoder": "efficientnet-lite0", "crop_top": 0.4, "input_hw": (192, 448)}
"""The strong model's defaults (issue 7's faithful recipe): a level camera's horizon is the
middle row, so cutting the top 40% before a 192x448 input gives the road six rows of grid
cells instead of three (answer-action agreement on the agent's town02 drives 0.952 -> 0.968).
EfficientNet-Lite0 rather than Lite2 (issue 13): on the same drives, dataset and seeds it
answered as well (neutral test 0.994 against 0.993; single heads 0.990 +- 0.003 against
0.990 +- 0.002; `benchmarks/vqa_seeds.py`) in 8.7 ms a frame against 12.3, which brings one
answer's p95 from 21 to 17 ms (`whydrive bench vqa`)."""
STRONG_TRAINING = {"lr": 3e-4, "patience": 2, "members": 3}
"""The strong model's training defaults: the recipe's learning rate and patience, and three
answer heads (issue 7 used five: 0.968 -> 0.9705 for one -> five; three keep the committed
checkpoint under 25 MB in float16)."""


SCENE_MODEL = {"image_encoder": "efficientnet-lite0+s16", "input_hw": (256, 448),
               "crop_top": 0.2, "mirror_augment": False, "grounding": True}
"""The strong model's defaults on a scene dataset: traffic lights' heads stand above the
horizon, which the maneuver recipe's 40% cut removes, so only the top 20% (sky) goes, and
a taller input keeps the same scale; the grounding head points at the answer's object.
Lite0 because each answer encodes a frame and its previous frame within a 40 ms bar: at
256x448 on two cores it takes 15 ms a frame, Lite2 21 ms. Its last stride-16 block rides
along (`+s16`): attention, pointer and box head run over 16x28 cells, since pedestrians
and lamps are often smaller than a stride-32 cell (issue 17, one dataset and seed: best
validation accuracy 0.721 in six epochs -> 0.752 in three; test 0.764 against the stride-32
model's 0.720, which was selected on loss). Mirroring is off: the
scene answers hold few left/right words, and mirrored features would double the 12 GB
cache."""


def paper_config(**kw) -> ModelConfig:
    return ModelConfig(kind="paper", use_prev_frame=False, mirror_augment=False, **kw)


def strong_config(**kw) -> ModelConfig:
    return ModelConfig(kind="strong", **{**STRONG_MODEL, **kw})


def config_for(kind: str, data: str | Path | None = None, **kw) -> ModelConfig:
    """A model kind's defaults (the strong model's for a scene dataset when `data` is one),
    `kw` on top."""
    if kind == "paper":
        return paper_config(**kw)
    if kind == "strong":
        if data is not None and _dataset_info(data).get("protocol") == "scene":
            return strong_config(**{**SCENE_MODEL, **kw})
        return strong_config(**kw)
    raise ValueError(f"model is {kind!r}, expected paper or strong")


SCENE_TRAINING = {"group_by_frame": True, "batch_size": 64, "lr": 5e-4, "members": 1,
                  "epochs": 12, "select": "accuracy"}
"""The strong model's training defaults on a scene dataset: batches of whole frames (each
frame's features computed once for its ~5 questions) and one answer head: an epoch of
82k questions takes minutes on two cores, not seconds. The epoch is picked on validation
accuracy: the loss turns up after the first or second epoch while accuracy still climbs
(stride-32 model: 0.697, 0.706, 0.719, 0.710, 0.721, 0.719 at validation losses 0.695,
0.695, 0.677, 0.858, 0.929, 0.950)."""


def train_config_for(kind: str, data: str | Path | None = None, **kw) -> TrainConfig:
    """The training defaults of a model kind, `kw` (None values ignored) on top; the image
    swap defaults to what the dataset's protocol needs (`default_image_swap`)."""
    base = dict(STRONG_TRAINING) if kind == "strong" else {}
    if data is not None:
        base["image_swap"] = default_image_swap(data)
        if kind == "strong" and _dataset_info(data).get("protocol") == "scene":
            base.update(SCENE_TRAINING)
    return TrainConfig(**{**base, **{k: v for k, v in kw.items() if v is not None}})


def _dataset_info(data: str | Path) -> dict:
    info = Path(data) / "meta" / "info.json"
    return json.loads(info.read_text()) if info.exists() else {}


def dataset_world(data: str | Path) -> dict:
    """What of the world a dataset's frames show that a live drive must show too: whether
    its drives drew far-side light heads (`TrafficConfig.far_signals`; any of them). From
    each source's record, or, for datasets built before sources kept it, from the drive
    log's own config where the drive is still there."""
    from whydrive.drivelog.writer import INFO_PATH

    far = False
    for src in _dataset_info(data).get("sources", []):
        f = src.get("far_signals")
        if f is None:
            info = Path(src["path"]) / INFO_PATH
            f = info.exists() and bool(
                (json.loads(info.read_text()).get("config") or {}).get("far_signals"))
        far = far or bool(f)
    return {"far_signals": far}


def default_image_swap(data: str | Path) -> float:
    """0.5 for datasets whose questions fix their answers (the paper protocol), else 0."""
    return 0.5 if _dataset_info(data).get("protocol") == "paper" else 0.0


def dataset_prev_offset(data: str | Path) -> float | None:
    """How much earlier a dataset's previous frames are (s); None where it does not say."""
    value = _dataset_info(data).get("prev_offset_s")
    return None if value is None else float(value)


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


def augmented(e: Example, variant: int, crop: bool) -> Example:
    """`e` with its frame and previous frame under augmentation `variant` (0: `e`)."""
    if variant == 0:
        return e
    from whydrive.vqa.augment import augment_key

    return replace(e, image=augment_key(variant, e.image, e.image, crop),
                   prev=augment_key(variant, e.image, e.prev, crop))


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
                 geometry: GridGeometry | None = None) -> None:
        self.cfg, self.cache, self.vocab = cfg, cache, vocab
        self.answer_index = {a: i for i, a in enumerate(answers)}
        self.sentences = sentences
        self.geometry = geometry
        self._targets: dict[tuple, tuple] = {}

    def __call__(self, exs: list[Example], by_frame: bool = False) -> dict:
        """`by_frame`: grids once per distinct frame, with `image_index` giving each
        question's (the strong model only; the same answers, less work)."""
        if by_frame and self.cfg.kind == "strong":
            first: dict[tuple[str, str], int] = {}
            index = [first.setdefault((e.image, e.prev), len(first)) for e in exs]
            frames = list(first)
            pooled, grid = self.cache.get([f[0] for f in frames])
            batch = {"pooled": pooled[index], "grid": grid,
                     "image_index": torch.tensor(index)}
            if self.cfg.reads_prev_frame:
                batch["prev_grid"] = self.cache.get([f[1] for f in frames])[1]
        else:
            pooled, grid = self.cache.get([e.image for e in exs])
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
        return batch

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


def build_model(cfg: ModelConfig, channels: int, grid_hw: tuple[int, int], vocab: Vocabulary,
                n_answers: int) -> nn.Module:
    if cfg.kind == "paper":
        return PaperVQA(cfg, channels, len(vocab.tokens), n_answers)
    return StrongVQA(cfg, channels, grid_hw, SentenceEmbeddings.dim, n_answers)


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
    keys = ("pooled", "grid", "prev_grid", "ground_target", "box_target")
    if "image_index" in batch:  # grids are per frame: swap the questions' frame indices
        keys = ("pooled", "image_index", "ground_target", "box_target")
    for key in keys:
        if key in batch:
            batch[key] = torch.where(swap.view(-1, *[1] * (batch[key].dim() - 1)),
                                     batch[key][other], batch[key])


def _loss(model: nn.Module, b: dict, tcfg: TrainConfig) -> torch.Tensor:
    """The answer's cross-entropy; with grounding also the pointer's cross-entropy against
    the box's cell shares, the box regression (smooth L1) in every cell the box covers and
    the objectness (whether the answer is about an object)."""
    if not (model.cfg.grounding and "has_box" in b and model.cfg.use_image):
        return F.cross_entropy(model(b), b["target"], ignore_index=-100)
    out = model.outputs(b)
    loss = F.cross_entropy(out["logits"], b["target"], ignore_index=-100)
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
                exs = [augmented(e, version[e.image], crop) for e in exs]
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
            a = augmented(e, v, not mcfg.grounding)
            need.add(a.image)
            if mcfg.reads_prev_frame:
                need.add(a.prev)
    cache.ensure(sorted(need), progress=progress)
    grid_hw = cache.grid_hw
    sentences = SentenceEmbeddings() if mcfg.kind == "strong" else None
    frame_hw = tuple(load_rgb(data / items[0].image).shape[:2])
    geometry = (GridGeometry(frame_hw, mcfg.crop_top, mcfg.pointer_hw(grid_hw))
                if mcfg.grounding else None)
    if mcfg.grounding and not any(i.box for i in items):
        raise ValueError(f"{data / (tcfg.split + '.csv')}: no row has a Box; a grounding "
                         f"model needs a scene dataset (`dataset build --protocol scene`)")
    batcher = Batcher(mcfg, cache, vocab, answers, sentences, geometry)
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
            "frame_hw": list(frame_hw), "refusal": _refusal(items, answers, sentences),
            "protocol": _dataset_info(data).get("protocol"), "world": dataset_world(data),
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


def _refusal(items: list[Item], answers: list[str], sentences: SentenceEmbeddings | None
             ) -> dict | None:
    """The far-question refusal (`vqa.refusal`), calibrated on the training questions of a
    dataset with an unanswerable family; None otherwise."""
    from whydrive.dataset.scene import template_key
    from whydrive.vqa.refusal import fit_refusal

    if sentences is None or not any(i.family for i in items):
        return None
    model = fit_refusal([i.question for i in items],
                        [template_key(i.question) or i.question for i in items],
                        [i.family != "unanswerable" for i in items],
                        lambda qs: sentences(qs).numpy(), answers)
    return None if model is None else model.to_dict()


def refit_refusal(model_dir: str | Path, data: str | Path | None = None) -> dict:
    """Re-fit a trained scene model's far-question refusal from its training questions
    (`data`, default the dataset it was trained on), keeping everything else: after a change
    to the calibration, without retraining. Rewrites the checkpoint in place; returns the
    old and new calibration."""
    _, ckpt = load_checkpoint(model_dir)
    file = Path(model_dir) / CHECKPOINT_FILE if Path(model_dir).is_dir() else Path(model_dir)
    kind = from_dict(ModelConfig, ckpt["model_config"]).kind
    if kind != "strong":
        raise ValueError(f"{file}: model_config.kind is {kind!r}; expected a strong model "
                         f"(the refusal compares the question's sentence embedding)")
    for field in ("train_config", "dataset"):
        if not ckpt.get(field):
            raise ValueError(f"{file}: field {field!r} is missing; expected a checkpoint "
                             f"written by `whydrive vqa train`")
    data = Path(data or ckpt["dataset"])
    tcfg = from_dict(TrainConfig, ckpt["train_config"])
    try:
        items = read_split(data, tcfg.split)
    except ValueError as e:
        raise ValueError(f"{e}; expected the scene dataset {file} was trained on") from None
    new = _refusal(items, ckpt["answers"], SentenceEmbeddings())
    if new is None:
        raise ValueError(f"{data}: split {tcfg.split!r} has no scene family or no "
                         f"unanswerable question; expected the scene dataset {file} was "
                         f"trained on")
    old = (ckpt.get("refusal") or {}).get("calibration")
    ckpt["refusal"] = new
    tmp = file.with_name(file.name + ".tmp")
    torch.save(ckpt, tmp)
    os.replace(tmp, file)
    return {"old": old, "new": new["calibration"]}


def load_checkpoint(path: str | Path) -> tuple[nn.Module, dict]:
    """The model and its checkpoint dict, from a directory or a model.pt file. Anything that
    is not a whydrive VQA checkpoint of this version raises ValueError in one sentence."""
    path = Path(path)
    file = path / CHECKPOINT_FILE if path.is_dir() else path
    expected = f"expected a directory written by `whydrive vqa train` (holding {CHECKPOINT_FILE})"
    if not file.exists():
        raise ValueError(f"{path}: no VQA checkpoint ({CHECKPOINT_FILE}); {expected}")
    if file.is_dir():
        raise ValueError(f"{file}: is a directory, not a VQA checkpoint file; {expected}")
    if file.stat().st_size == 0:
        raise ValueError(f"{file}: the file is empty, not a VQA checkpoint; {expected}")
    try:
        ckpt = torch.load(file, map_location="cpu", weights_only=False)
    except Exception as e:  # torch raises UnpicklingError, RuntimeError, EOFError, ... here
        reason = (str(e).splitlines() or [type(e).__name__])[0].strip().split(". ")[0][:120]
        raise ValueError(f"{file}: not a readable PyTorch checkpoint ({reason}); "
                         f"{expected}") from None
    return model_from_checkpoint(ckpt, str(file)), ckpt


def model_from_checkpoint(ckpt: dict, where: str = "checkpoint") -> nn.Module:
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        got = (f"field 'format' is {ckpt.get('format')!r}" if isinstance(ckpt, dict)
               else f"it holds a {type(ckpt).__name__}")
        raise ValueError(f"{where}: not a whydrive VQA checkpoint ({got}, expected "
                         f"{CHECKPOINT_FORMAT!r})")
    if ckpt.get("version") != CHECKPOINT_VERSION:
        raise ValueError(f"{where}: checkpoint version {ckpt.get('version')!r} does not match "
                         f"this code (version {CHECKPOINT_VERSION}); retrain it")
    # The fields every checkpoint of this version holds, with their types.
    fields = {"model_config": dict, "vocab": list, "answers": list, "image_channels": int,
              "grid_hw": list, "state_dict": dict, "temperature": (int, float)}
    for key, kind in fields.items():
        value = ckpt.get(key)
        if not isinstance(value, kind) or isinstance(value, bool):
            got = "missing" if key not in ckpt else f"a {type(value).__name__}"
            raise ValueError(f"{where}: field {key!r} is {got}, expected "
                             f"{getattr(kind, '__name__', 'a number')}; the checkpoint is "
                             f"damaged, retrain it")
    if not ckpt["answers"] or len(ckpt["grid_hw"]) != 2:
        raise ValueError(f"{where}: fields 'answers' and 'grid_hw' must be a non-empty list and "
                         f"[h, w]; the checkpoint is damaged, retrain it")
    mcfg = from_dict(ModelConfig, ckpt["model_config"], where=f"{where}: model_config")
    if mcfg.kind not in ("paper", "strong"):
        raise ValueError(f"{where}: model_config.kind is {mcfg.kind!r}, expected paper or strong")
    if mcfg.vgg_weights and not Path(mcfg.vgg_weights).is_file():
        raise ValueError(f"{where}: model_config.vgg_weights names {mcfg.vgg_weights}, which "
                         f"is not there; the VGG-19 weights must stay where they were at "
                         f"training")
    vocab = Vocabulary.from_tokens(ckpt["vocab"])
    try:
        members = [build_model(mcfg, ckpt["image_channels"], tuple(ckpt["grid_hw"]), vocab,
                               len(ckpt["answers"])) for _ in range(int(ckpt.get("members", 1)))]
    except (TypeError, ValueError, RuntimeError) as e:
        raise ValueError(f"{where}: model_config cannot build a {mcfg.kind} model "
                         f"({str(e).splitlines()[0] if str(e) else type(e).__name__})") from None
    if not members:
        raise ValueError(f"{where}: field 'members' is {ckpt.get('members')!r}, expected at "
                         f"least 1")
    model = members[0] if len(members) == 1 else Ensemble(members)
    try:
        model.load_state_dict(ckpt["state_dict"])
    except (RuntimeError, TypeError, AttributeError) as e:
        first = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise ValueError(f"{where}: weights do not match this code's {mcfg.kind} model "
                         f"({first})") from None
    return model.eval()


def baseline(cfg: ModelConfig, which: str) -> ModelConfig:
    if which == "question_only":
        return replace(cfg, use_image=False)
    if which == "image_only":
        return replace(cfg, use_question=False)
    raise ValueError(which)
