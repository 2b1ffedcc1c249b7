"""`whydrive vqa train` and `vqa crossval`: the commands that train models (the evaluating
ones are in `vqa_evaluate`, `vqa ask` in `vqa_ask`)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import typer

from whydrive.cli.app import vqa_app
from whydrive.cli.checks import (
    _at_least,
    _choice,
    _fail,
    _out_dir,
    _removed_on_failure,
    _seed,
    _split_rows,
    _torch_setup,
    _vqa_checkpoint,
    _within,
)

MODEL_KINDS = ("paper", "strong")
IMAGE_ENCODERS = ("efficientnet-lite2", "efficientnet-lite0", "efficientnet-lite2+s16",
                  "efficientnet-lite0+s16", "efficientnet-lite2+s16c",
                  "efficientnet-lite0+s16c", "vgg19")
MIN_INPUT_SIDE = 32
"""The image encoders' stride: a smaller input gives no grid cell."""


def _is_checkpoint_dir(path: Path) -> bool:
    return (path / "model.pt").is_file()


@vqa_app.command("train")
def vqa_train(data: Path = typer.Option(..., "--data", help="dataset directory"),
              model: str = typer.Option("paper", "--model", help="paper or strong"),
              out: Path = typer.Option(..., "--out"),
              split: str = typer.Option("train", "--split"),
              seed: int = typer.Option(None, "--seed", show_default="0; with --init the "
                                       "start's (it draws the validation segments)"),
              epochs: int = typer.Option(None, "--epochs", help="most epochs (default: "
                                         "strong on a scene dataset 12, else 60)"),
              image_encoder: str = typer.Option(None, "--image-encoder",
                                                help="efficientnet-lite0 (strong's default), "
                                                     "efficientnet-lite2 (paper's), either "
                                                     "with +s16 (strong: attention and "
                                                     "pointer on the stride-16 grid) or "
                                                     "vgg19"),
              vgg_weights: Path = typer.Option(None, "--vgg-weights",
                                               help="local torchvision vgg19 state dict"),
              image_swap: float = typer.Option(
                  None, "--image-swap", help="share of training questions paired with another "
                  "frame's image; default 0.5 for the paper protocol (its questions fix the "
                  "answer), else 0"),
              lr: float = typer.Option(None, "--lr", help="Adam learning rate (default: "
                                       "strong 3e-4, paper 1e-3)"),
              patience: int = typer.Option(None, "--patience", help="epochs without a better "
                                           "validation score before stopping (default: strong "
                                           "2, paper 8)"),
              select: str = typer.Option(None, "--select", help="validation score that picks "
                                         "the epoch kept: loss (default) or accuracy"),
              crop_top: float = typer.Option(None, "--crop-top", help="share of the frame's "
                                             "height cut off the top before the encoder "
                                             "(default: strong 0.4, paper 0)"),
              input_hw: str = typer.Option(None, "--input-hw", help="encoder input HxW "
                                           "(default: strong 192x448, paper 192x256)"),
              point_weight: float = typer.Option(None, "--point-weight", help="grounding "
                                                 "models: weight of the pointer's loss beside "
                                                 "the answer's (default 1)"),
              members: int = typer.Option(None, "--members", help="answer heads trained from "
                                          "successive seeds, answering with their mean "
                                          "probabilities (shared image features; default: "
                                          "strong 3, paper 1)"),
              augment: int = typer.Option(0, "--augment", help="augmented versions of each "
                                          "training frame (colour jitter, crop, blur, JPEG), "
                                          "one drawn per frame and epoch"),
              augment_style: str = typer.Option(None, "--augment-style", help="with "
                                                "--augment: basic (default) or strong "
                                                "(also haze, white balance, gamma, noise)"),
              count_cells: bool = typer.Option(False, "--count-cells", help="strong: add the "
                                               "counting pathway (sigmoid scores per grid "
                                               "cell, summed)"),
              object_density: bool = typer.Option(False, "--object-density", help="strong, "
                                                  "scene dataset: add the density head "
                                                  "(cars and pedestrians per grid cell, "
                                                  "trained on the dataset's objects.json)"),
              density_kernel: int = typer.Option(None, "--density-kernel", help="with "
                                                 "--object-density: 1 (each cell alone, "
                                                 "default) or 3 (3x3 convolutions over the "
                                                 "cells first)"),
              init: Path = typer.Option(None, "--init", help="checkpoint to go on training "
                                        "from (its model config and weights; the start is "
                                        "scored first and kept if no epoch beats it)")
              ) -> None:
    """Train a VQA model on a dataset split (validation: whole segments; early stopping).
    The strong model's defaults are the faithful recipe (README)."""
    _choice("--model", model, MODEL_KINDS)
    if seed is not None:
        _seed(seed)
    if epochs is not None:
        _at_least("--epochs", epochs, 1)
    if members is not None:
        _at_least("--members", members, 1)
    _check_augment(augment, augment_style)
    _check_lr(lr)
    if patience is not None:
        _at_least("--patience", patience, 0)
    if select is not None:
        from whydrive.vqa.recipes import SELECT_SCORES

        _choice("--select", select, SELECT_SCORES)
    if image_swap is not None:
        _within("--image-swap", image_swap, 0.0, 1.0)
    if point_weight is not None and not 0 <= point_weight <= 100:
        _fail(f"--point-weight is {point_weight}, expected a weight from 0 to 100")
    kw: dict = {}
    if crop_top is not None:
        _within("--crop-top", crop_top, 0.0, 1.0, high_open=True)
        kw["crop_top"] = crop_top
    if input_hw:
        parts = input_hw.lower().split("x")
        if len(parts) != 2 or not all(p.isdigit() and int(p) >= MIN_INPUT_SIDE for p in parts):
            _fail(f"--input-hw is {input_hw!r}, expected HxW such as 192x448, each side at "
                  f"least {MIN_INPUT_SIDE}")
        kw["input_hw"] = (int(parts[0]), int(parts[1]))
    if image_encoder:
        _choice("--image-encoder", image_encoder, IMAGE_ENCODERS)
        if model != "strong" and image_encoder.endswith(("+s16", "+s16c")):
            _fail(f"--image-encoder {image_encoder} is for --model strong (its attention "
                  f"runs over the stride-16 cells); the {model} model pools the grid")
        kw["image_encoder"] = image_encoder
    if count_cells:
        if model != "strong":
            _fail(f"--count-cells is for --model strong (it sums scores over the attention's "
                  f"grid cells); the {model} model pools the grid")
        kw["count_cells"] = True
    if object_density:
        if model != "strong":
            _fail(f"--object-density is for --model strong (its density maps run over the "
                  f"attention's grid cells); the {model} model pools the grid")
        from whydrive.dataset.scene_build import OBJECTS_FILE

        if not (data / OBJECTS_FILE).is_file():
            _fail(f"--object-density: {data / OBJECTS_FILE} does not exist; expected a scene "
                  f"dataset built with its objects (`dataset build --protocol scene`)")
        kw["object_density"] = True
    if density_kernel is not None:
        if not object_density:
            _fail(f"--density-kernel {density_kernel} is for --object-density; add it or drop "
                  f"--density-kernel")
        _choice("--density-kernel", str(density_kernel), ("1", "3"))
        kw["density_kernel"] = density_kernel
    if vgg_weights:
        if not vgg_weights.is_file():
            _fail(f"--vgg-weights {vgg_weights}: no such file; expected torchvision's vgg19 "
                  f"state dict")
        kw["image_encoder"], kw["vgg_weights"] = "vgg19", str(vgg_weights)
        kw["input_hw"] = (224, 224)
    _split_rows(data, split)
    _out_dir("--out", out, "VQA checkpoint (model.pt)", _is_checkpoint_dir)
    if out.resolve() == data.resolve():
        _fail(f"--out {out} is the --data directory; expected a directory of its own")
    mcfg = None
    if init is not None:
        given = [f for f, v in (("--image-encoder", image_encoder),
                                ("--vgg-weights", vgg_weights), ("--crop-top", crop_top),
                                ("--input-hw", input_hw),
                                ("--count-cells", count_cells or None),
                                ("--object-density", object_density or None),
                                ("--density-kernel", density_kernel))
                 if v is not None]
        if given:
            _fail(f"--init {init} brings its own model config; drop {', '.join(given)}")
        start_file = init / "model.pt" if init.is_dir() else init
        if start_file.resolve() == (out / "model.pt").resolve():
            _fail(f"--init {init} is the checkpoint --out {out} would write; expected another "
                  f"directory, so that the start stays as it was")
        from whydrive.config import from_dict
        from whydrive.vqa.models import ModelConfig

        start = _vqa_checkpoint(init)
        mcfg = from_dict(ModelConfig, start["model_config"], where=f"{init}: model_config")
        model = mcfg.kind
        heads = int(start.get("members") or 1)
        if members is None:  # each head goes on from its own
            members = heads
        elif members != heads:
            _fail(f"--members is {members}, but --init {init} has {heads} answer head(s); "
                  f"expected the same number, each going on from its own")
        if seed is None:  # the same validation segments as the start's training
            seed = int((start.get("train_config") or {}).get("seed", 0))
    seed = 0 if seed is None else seed
    _torch_setup()
    from whydrive.vqa.recipes import config_for, train_config_for
    from whydrive.vqa.train import train_vqa

    with _removed_on_failure(out):
        try:
            tcfg = train_config_for(model, data, split=split, seed=seed, epochs=epochs,
                                    members=members, lr=lr, patience=patience,
                                    select=select, image_swap=image_swap,
                                    point_weight=point_weight, augment=augment,
                                    augment_style=augment_style)
            if init is not None:
                tcfg = replace(tcfg, init=str(init))
            ckpt = train_vqa(data, out, mcfg or config_for(model, data, **kw), tcfg)
        except ValueError as e:
            _fail(str(e))
    epoch = ckpt["best_epoch"]

    def kept(history: list[dict], e: int) -> float | None:  # -1: the --init start was kept
        return history[e].get("val_accuracy") if e >= 0 else None

    if ckpt["members"] == 1:
        val = kept(ckpt["history"], epoch)
    else:
        val = [kept(h, e) for h, e in zip(ckpt["history"], epoch, strict=True)]
    start = ckpt.get("start_scores")
    if isinstance(start, list):
        start = [s.get("val_accuracy") for s in start]
    elif start is not None:
        start = start.get("val_accuracy")
    typer.echo(json.dumps({"out": str(out), "best_epoch": epoch, "val_accuracy": val,
                           **({"start_val_accuracy": start} if start is not None else {}),
                           "temperature": ckpt["temperature"]}))


def _check_lr(lr: float | None) -> None:
    if lr is not None and not 0 < lr <= 1:
        _fail(f"--lr is {lr}, expected a learning rate above 0 and at most 1")


def _check_augment(augment: int, style: str | None) -> None:
    _at_least("--augment", augment, 0)
    if style is not None:
        from whydrive.vqa.augment import STYLES

        _choice("--augment-style", style, STYLES)
        if not augment:
            _fail("--augment-style needs --augment N (N of 1 or more): without augmented "
                  "frames there is nothing to style")


@vqa_app.command("crossval")
def vqa_crossval(data: Path = typer.Option(..., "--data", help="dataset directory"),
                 model: str = typer.Option("strong", "--model", help="paper or strong"),
                 out: Path = typer.Option(..., "--out"),
                 split: str = typer.Option("all", "--split", help="split to fold"),
                 folds: int = typer.Option(5, "--folds"),
                 seed: int = typer.Option(0, "--seed"),
                 init: Path = typer.Option(None, "--init",
                                           help="a checkpoint to fine-tune in every fold "
                                                "(its model config is used)"),
                 epochs: int = typer.Option(None, "--epochs", help="most epochs per fold "
                                            "(default: the model's)"),
                 lr: float = typer.Option(None, "--lr", help="Adam learning rate (default: "
                                          "the model's)"),
                 augment: int = typer.Option(0, "--augment", help="augmented versions of "
                                             "each training frame, as for vqa train"),
                 augment_style: str = typer.Option(None, "--augment-style",
                                                   help="with --augment: basic or strong"),
                 baselines: bool = typer.Option(True, "--baselines/--no-baselines",
                                                help="also train each fold's question-only "
                                                     "baseline"),
                 as_json: bool = typer.Option(False, "--json")) -> None:
    """K-fold cross-validation by segment (e.g. on the imported VQA-AD frames); with --init,
    each fold fine-tunes that model (e.g. one trained on whydrive's frames)."""
    _choice("--model", model, MODEL_KINDS)
    _at_least("--folds", folds, 2)
    _seed(seed)
    if epochs is not None:
        _at_least("--epochs", epochs, 1)
    _check_lr(lr)
    _check_augment(augment, augment_style)
    rows = _split_rows(data, split)
    segments: dict[str, set[str]] = {}
    for r in rows:
        segments.setdefault(r["Category"], set()).add(r["Segment"])
    fewest = min(segments, key=lambda c: len(segments[c]))
    if len(segments[fewest]) < folds:
        _fail(f"--folds is {folds}, but category {fewest!r} of {data / (split + '.csv')} has "
              f"{len(segments[fewest])} segment(s); expected at most that many folds")
    mcfg = None
    if init is not None:
        ckpt = _vqa_checkpoint(init)
        from whydrive.config import from_dict
        from whydrive.vqa.models import ModelConfig

        mcfg = from_dict(ModelConfig, ckpt["model_config"], where=f"{init}: model_config")
        model = mcfg.kind
    _out_dir("--out", out)
    _torch_setup()
    from whydrive.vqa.crossval import cross_validate
    from whydrive.vqa.recipes import config_for, train_config_for

    tcfg = train_config_for(model, data, seed=seed, epochs=epochs, lr=lr, augment=augment,
                            augment_style=augment_style)
    if init is not None:
        tcfg = replace(tcfg, init=str(init))
    with _removed_on_failure(out):
        try:
            res = cross_validate(data, out, mcfg or config_for(model), tcfg, split=split,
                                 folds=folds, baselines=baselines, progress=not as_json)
        except ValueError as e:
            _fail(str(e))
    typer.echo(json.dumps({k: v for k, v in res.items() if k != "per_fold"} if not as_json
                          else res))
