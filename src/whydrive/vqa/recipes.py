"""Recipes: the configs a VQA model trains under, each model kind's defaults (and the scene
dataset's), and what a dataset's own record sets in them.

The numbers behind each default are in its docstring; `vqa.train` trains under them and
`vqa.checkpoint` stores them beside the weights.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path

from whydrive.vqa.models import ModelConfig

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
    density_weight: float = 1.0
    """Object-density models (`ModelConfig.object_density`): weight of the density maps'
    loss (`vqa.train._density_loss`) beside the answer's."""
    members: int = 1
    """Answer heads trained alike from seeds `seed`, `seed + 1`, ...; the model answers with
    their mean probabilities. They share the frozen image features, so each extra member
    costs one more training run but next to nothing per answer."""
    seed: int = 0
    augment: int = 0
    """Augmented versions of each training frame (`whydrive.vqa.augment`: colour jitter,
    a crop unless the model points at boxes, blur, JPEG), each cached like a frame;
    training draws the frame or one of them per frame and epoch. 0: none."""
    augment_style: str = "basic"
    """`basic` (colour jitter, crop, blur, JPEG) or `strong` (those and haze, white balance,
    gamma, sensor noise; `whydrive.vqa.augment.STYLES`)."""
    init: str | None = None
    """A checkpoint directory to start from (fine-tuning, e.g. a model trained on whydrive's
    frames then on CARLA's): member k starts from its member k (mod its count). It must be
    of the same model config, with the dataset's answers in the same order."""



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
        if data is not None and dataset_info(data).get("protocol") == "scene":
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
        if kind == "strong" and dataset_info(data).get("protocol") == "scene":
            base.update(SCENE_TRAINING)
    return TrainConfig(**{**base, **{k: v for k, v in kw.items() if v is not None}})


def dataset_info(data: str | Path) -> dict:
    """A dataset's `meta/info.json` ({} where it has none)."""
    info = Path(data) / "meta" / "info.json"
    return json.loads(info.read_text()) if info.exists() else {}


def dataset_world(data: str | Path) -> dict:
    """What of the world a dataset's frames show that a live drive must show too: whether
    its drives drew far-side light heads (`TrafficConfig.far_signals`; any of them). From
    each source's record, or, for datasets built before sources kept it, from the drive
    log's own config where the drive is still there."""
    from whydrive.drivelog.writer import INFO_PATH

    far = False
    for src in dataset_info(data).get("sources", []):
        f = src.get("far_signals")
        if f is None:
            info = Path(src["path"]) / INFO_PATH
            f = info.exists() and bool(
                (json.loads(info.read_text()).get("config") or {}).get("far_signals"))
        far = far or bool(f)
    return {"far_signals": far}


def default_image_swap(data: str | Path) -> float:
    """0.5 for datasets whose questions fix their answers (the paper protocol), else 0."""
    return 0.5 if dataset_info(data).get("protocol") == "paper" else 0.0


def dataset_prev_offset(data: str | Path) -> float | None:
    """How much earlier a dataset's previous frames are (s); None where it does not say."""
    value = dataset_info(data).get("prev_offset_s")
    return None if value is None else float(value)


def baseline(cfg: ModelConfig, which: str) -> ModelConfig:
    if which == "question_only":
        return replace(cfg, use_image=False)
    if which == "image_only":
        return replace(cfg, use_question=False)
    raise ValueError(which)
