"""`whydrive demo`: the end-to-end job."""

from __future__ import annotations

import sys
from pathlib import Path

import typer

from whydrive.cli.app import app
from whydrive.cli.checks import _out_dir, _seed


@app.command("demo")
def demo(out: Path = typer.Option(Path("out/demo"), "--out"),
         seed: int = typer.Option(0, "--seed")) -> None:
    """The end-to-end job on the embedded default (see README)."""
    _seed(seed)
    _out_dir("--out", out)
    from whydrive.demo import run_demo

    sys.exit(run_demo(out, seed))
