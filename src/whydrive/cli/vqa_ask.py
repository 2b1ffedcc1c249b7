"""`whydrive vqa ask`: one question about one frame, or a batch file of them."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from whydrive.cli.app import vqa_app
from whydrive.cli.checks import (
    _explainer,
    _fail,
    _image,
    _torch_setup,
    _vqa_dir,
)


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
