"""`whydrive vqa evaluate`, `vqa faithfulness` and the re-fits of a trained model's
question-side parts (`vqa refusal`, `vqa answer-types`)."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from whydrive.cli.app import vqa_app
from whydrive.cli.checks import (
    _at_least,
    _choice,
    _drive_log,
    _fail,
    _out_dir,
    _removed_on_failure,
    _split_rows,
    _torch_setup,
    _vqa_checkpoint,
)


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
                "grounding", "refusal", "per_town", "per_town_family")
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
