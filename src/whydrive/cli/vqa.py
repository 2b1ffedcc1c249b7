"""`whydrive vqa`: train, evaluate, crossval, faithfulness, ask."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import typer

from whydrive.cli.app import vqa_app
from whydrive.cli.checks import (
    _at_least,
    _choice,
    _drive_log,
    _explainer,
    _fail,
    _image,
    _out_dir,
    _removed_on_failure,
    _seed,
    _split_rows,
    _vqa_checkpoint,
    _vqa_dir,
    _within,
)


def _torch_setup() -> None:
    import torch

    torch.set_flush_denormal(True)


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
              count_cells: bool = typer.Option(False, "--count-cells", help="strong: add the "
                                               "counting pathway (sigmoid scores per grid "
                                               "cell, summed)"),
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
    _at_least("--augment", augment, 0)
    if lr is not None and not 0 < lr <= 1:
        _fail(f"--lr is {lr}, expected a learning rate above 0 and at most 1")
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
                                ("--count-cells", count_cells or None)) if v is not None]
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
                                    point_weight=point_weight, augment=augment)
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


@vqa_app.command("evaluate")
def vqa_evaluate(model: Path = typer.Option(..., "--model", help="checkpoint directory"),
                 data: Path = typer.Option(..., "--data"),
                 split: str = typer.Option("test", "--split"),
                 out: Path = typer.Option(None, "--out", help="report directory"),
                 baselines: bool = typer.Option(True, "--baselines/--no-baselines"),
                 train_data: Path = typer.Option(
                     None, "--train-data", show_default="the dataset the model names",
                     help="the model's training data (for the baselines, and a scene "
                     "dataset's majority answers), where it is elsewhere or was rebuilt"),
                 as_json: bool = typer.Option(False, "--json")) -> None:
    """Accuracy, per category (Table III), confusion, CI, ECE and baselines; a report."""
    _split_rows(data, split)
    if out is not None:
        _out_dir("--out", out)
    ckpt = _vqa_checkpoint(model)
    from whydrive.dataset.layout import read_split_rows
    from whydrive.vqa.scene_eval import is_scene_dataset

    scene = is_scene_dataset(data)
    if baselines or scene:
        # The baselines are trained on the model's own training split, and a scene
        # dataset's majority answers are its training split's: check it now, not after the
        # model has been scored.
        train_split = (ckpt.get("train_config") or {}).get("split", "train")
        tdata = train_data or Path(str(ckpt.get("dataset")))
        try:
            read_split_rows(tdata, train_split)
        except ValueError as e:
            named = "--train-data" if train_data else "the training data it names"
            skip = "" if scene else "; give --no-baselines to skip them"
            _fail(f"{model}: its {'baselines and ' if baselines else ''}majority answers need "
                  f"{named}, and {e}; give --train-data with its training split (a rebuild "
                  f"of the same dataset){skip}")
    _torch_setup()
    from whydrive.vqa.evaluate import evaluate_vqa
    from whydrive.vqa.scene_eval import evaluate_scene

    with _removed_on_failure(out):
        try:
            res = (evaluate_scene if scene else evaluate_vqa)(
                model, data, split, out, baselines=baselines, train_data=train_data,
                progress=not as_json)
        except ValueError as e:
            _fail(str(e))
    keys = ("n", "accuracy", "per_category", "confusion", "ci95", "ece", "baselines",
            "false_premise_corrected", "true_premise_answered")
    if scene:
        keys = ("n", "accuracy", "ci95", "ece", "per_family", "baselines", "cause_confusion",
                "grounding", "refusal", "per_town")
    typer.echo(json.dumps({k: res[k] for k in keys if k in res}))


@vqa_app.command("refusal")
def vqa_refusal(model: Path = typer.Option(..., "--model", help="checkpoint directory"),
                data: Path = typer.Option(None, "--data", show_default="the dataset it was "
                                          "trained on", help="its scene dataset")) -> None:
    """Re-fit a scene model's far-question refusal from its training questions (after a
    change to the calibration), keeping its weights; prints the old and new calibration."""
    from whydrive.vqa.refusal import refit_refusal

    _print_refit(refit_refusal, model, data)


@vqa_app.command("answer-types")
def vqa_answer_types(model: Path = typer.Option(..., "--model", help="checkpoint directory"),
                     data: Path = typer.Option(None, "--data", show_default="the dataset it "
                                               "was trained on", help="its scene dataset")
                     ) -> None:
    """Fit (or re-fit) which answers each family of question takes, from a scene model's
    training questions (`whydrive.vqa.answer_types`), keeping its weights: a model trained
    before answer types existed gains them. Prints the old and new calibration."""
    from whydrive.vqa.answer_types import refit_answer_types

    _print_refit(refit_answer_types, model, data)


def _print_refit(refit, model: Path, data: Path | None) -> None:
    """Run a re-fit of a checkpoint's question-side part and print its old and new
    calibration (`vqa refusal`, `vqa answer-types`)."""
    _vqa_checkpoint(model)
    _torch_setup()
    try:
        typer.echo(json.dumps(refit(model, data)))
    except ValueError as e:
        _fail(str(e))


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
                 as_json: bool = typer.Option(False, "--json")) -> None:
    """K-fold cross-validation by segment (e.g. on the imported VQA-AD frames); with --init,
    each fold fine-tunes that model (e.g. one trained on whydrive's frames)."""
    _choice("--model", model, MODEL_KINDS)
    _at_least("--folds", folds, 2)
    _seed(seed)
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

    tcfg = train_config_for(model, data, seed=seed)
    if init is not None:
        tcfg = replace(tcfg, init=str(init))
    with _removed_on_failure(out):
        try:
            res = cross_validate(data, out, mcfg or config_for(model), tcfg, split=split,
                                 folds=folds, progress=not as_json)
        except ValueError as e:
            _fail(str(e))
    typer.echo(json.dumps({k: v for k, v in res.items() if k != "per_fold"} if not as_json
                          else res))


@vqa_app.command("faithfulness")
def vqa_faithfulness(model: list[Path] = typer.Option(..., "--model",
                                                     help="checkpoint dir(s), side by side"),
                     drives: list[Path] = typer.Option(..., "--drives"),
                     out: Path = typer.Option(..., "--out"),
                     every: int = typer.Option(10, "--every", help="explain every k-th frame"),
                     protocol: str = typer.Option(
                         "maneuver", "--protocol", help="maneuver (the why-question's "
                         "maneuver) or scene (the cause answers, re-rendered without their "
                         "cause, and the maneuver part with the action question)"),
                     as_json: bool = typer.Option(False, "--json")) -> None:
    """Answers against what the agent did: agreement, mirror swaps, controls, flips; with
    --protocol scene also the causes, and whether a cause answer changes when the cause is
    taken out of the re-rendered frame."""
    _at_least("--every", every, 1)
    _choice("--protocol", protocol, ("maneuver", "scene"))
    for d in drives:
        _drive_log(d)
    _out_dir("--out", out)
    for m in model:
        _vqa_checkpoint(m)
    _torch_setup()
    from whydrive.vqa.faithfulness import faithfulness, write_faithfulness_report

    if protocol == "scene":
        if len(model) != 1:
            _fail(f"--model is given {len(model)} times; --protocol scene checks one model")
        from whydrive.vqa.faithfulness import SCENE_ACTION
        from whydrive.vqa.scene_faithfulness import scene_faithfulness, write_scene_faithfulness

        with _removed_on_failure(out):
            try:
                res, df = scene_faithfulness(model[0], drives, every=every,
                                             progress=not as_json)
                man, _ = faithfulness(model[0], drives, every=every, progress=not as_json,
                                      question=SCENE_ACTION)
            except ValueError as e:
                _fail(str(e))
            report = write_scene_faithfulness(out, res, df, man)
        typer.echo(json.dumps({**res, "maneuver": man}))
        if not as_json:
            typer.echo(f"report: {report}")
        return

    results = {}
    with _removed_on_failure(out):
        try:
            for m in model:
                res, df = faithfulness(m, drives, every=every, progress=not as_json)
                results[f"{res['model']}:{m.name}"] = (res, df)
        except ValueError as e:
            _fail(str(e))
        report = write_faithfulness_report(out, results)
    summary = {k: v[0] for k, v in results.items()}
    typer.echo(json.dumps(next(iter(summary.values())) if len(summary) == 1 else summary))
    if not as_json:
        typer.echo(f"report: {report}")


def _batch_requests(batch: Path) -> list[tuple[str, Path, str, Path | None]]:
    """(where, image, question, previous image or None) of each line of a JSONL batch."""
    example = '{"image": "frame.jpg", "question": "Why is the car doing this?"}'
    if not batch.is_file():
        _fail(f"--batch {batch}: no such file; expected a JSONL file of lines like {example}")
    try:
        text = batch.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        _fail(f"--batch {batch}: not UTF-8 text; expected a JSONL file of lines like {example}")
    requests = []
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        where = f"{batch}:{n}"
        try:
            req = json.loads(line)
        except json.JSONDecodeError as e:
            _fail(f"{where}: not valid JSON ({e.msg}); expected a line like {example}")
        if not isinstance(req, dict):
            _fail(f"{where}: holds a JSON {type(req).__name__}; expected a line like {example}")
        for key in ("image", "question"):
            if not isinstance(req.get(key), str) or not req[key].strip():
                _fail(f"{where}: field {key!r} is missing or empty; expected a line like "
                      f"{example}")
        prev = req.get("prev_image")
        if prev is not None and not (isinstance(prev, str) and prev.strip()):
            _fail(f"{where}: field 'prev_image' is {prev!r}; expected the path of an earlier "
                  f"frame, or no such field")
        requests.append((where, Path(req["image"]), req["question"],
                         Path(prev) if prev else None))
    if not requests:
        _fail(f"--batch {batch}: holds no requests; expected lines like {example}")
    return requests


def _check_pair(where: str, image: Path, prev: Path | None) -> None:
    """Both frames decode, and are of one camera (the same size)."""
    frame = _image(image, where)
    if prev is not None:
        before = _image(prev, where)
        if before.shape != frame.shape:
            _fail(f"{where + ': ' if where else ''}the previous frame {prev} is "
                  f"{before.shape[1]}x{before.shape[0]} and the frame {image} "
                  f"{frame.shape[1]}x{frame.shape[0]}; expected two frames of one camera "
                  f"(the same size)")


@vqa_app.command("ask")
def vqa_ask(model: Path = typer.Option(None, "--model", show_default="models/vqa-town01",
                                       help="checkpoint directory (default: the committed "
                                            "explainer)"),
            image: Path = typer.Option(None, "--image"),
            question: str = typer.Option(None, "--question"),
            prev_image: Path = typer.Option(None, "--prev-image",
                                            help="an earlier frame of the same camera, from "
                                                 "which the strong model reads the motion"),
            batch: Path = typer.Option(None, "--batch",
                                       help='JSONL of {"image", "question"[, "prev_image"]}'),
            as_json: bool = typer.Option(False, "--json")) -> None:
    """Top-5 answers with probabilities for an image and a question."""
    if batch is not None:
        if image is not None or question is not None or prev_image is not None:
            _fail("--batch takes images and questions from its file; leave out --image, "
                  "--question and --prev-image")
        requests = _batch_requests(batch)
    else:
        if image is None or question is None:
            _fail("give --image and --question, or --batch FILE.jsonl")
        if not question.strip():
            _fail("--question is empty; expected a question such as 'Why is the car doing "
                  "this?'")
        requests = [("", image, question, prev_image)]
    # Every image is decoded once before the model loads, so a bad line stops the batch
    # before any answer is printed.
    for where, img, _, prev in requests:
        _check_pair(where, img, prev)
    model = _vqa_dir(model)
    _torch_setup()
    from whydrive.vqa.encoders import load_rgb

    ex = _explainer(model)
    single = [r for r in requests if r[3] is None]
    if ex.config.reads_prev_frame and single:
        if batch is None:
            typer.echo("note: no --prev-image: answered from a single frame, so motion is not "
                       "seen", err=True)
        else:
            typer.echo(f'note: {len(single)} of {len(requests)} line(s) of {batch} have no '
                       f'"prev_image": answered from a single frame, so motion is not seen',
                       err=True)
    import numpy as np

    for _, img, q, prev in requests:
        frame = load_rgb(img)
        p, ev = ex.answer([frame], [q], None if prev is None else [load_rgb(prev)])
        top = [(ex.answers[i], float(p[0][i])) for i in np.argsort(-p[0])[:5]]
        # A grounding model also says where the object its answer is about is.
        where = None
        if ev is not None and ev[0].p_object >= 0.5:
            where = {"box": [round(v, 1) for v in ev[0].box],
                     "point": [round(v, 1) for v in ev[0].point],
                     "p_object": round(ev[0].p_object, 4)}
        if as_json or batch is not None:
            typer.echo(json.dumps({"top5": [{"answer": a, "p": round(v, 6)} for a, v in top],
                                   **({"evidence": where} if ev is not None else {})}))
        else:
            for a, v in top:
                typer.echo(f"{v:6.3f}  {a}")
            if where is not None:
                x0, y0, x1, y1 = where["box"]
                typer.echo(f"about the object at x {x0:.0f}-{x1:.0f}, y {y0:.0f}-{y1:.0f} "
                           f"(p {where['p_object']:.2f})")
