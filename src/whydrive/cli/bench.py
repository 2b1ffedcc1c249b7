"""`whydrive bench`: measured figures, printed as JSON."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from whydrive.cli.app import bench_app
from whydrive.cli.checks import _at_least, _choice, _fail, _vqa_checkpoint, _vqa_dir


@bench_app.command("sim")
def bench_sim(as_json: bool = typer.Option(True, "--json/--no-json"),
              runs: int = typer.Option(5, "--runs"),
              traffic: str = typer.Option("none", "--traffic",
                                          help="none, light or busy: SUMO's traffic too")
              ) -> None:
    """State-only env steps per second on random town01 routes (median of runs), wall
    clock and this process's CPU time."""
    _at_least("--runs", runs, 1)
    _choice("--traffic", traffic, ("none", "light", "busy"))
    from whydrive.bench.sim import sim_steps_per_s

    typer.echo(json.dumps(sim_steps_per_s(runs=runs, traffic=traffic)))


@bench_app.command("render")
def bench_render(as_json: bool = typer.Option(True, "--json/--no-json"),
                 runs: int = typer.Option(5, "--runs"),
                 traffic: str = typer.Option("none", "--traffic",
                                             help="none, light or busy: every actor drawn, "
                                                  "and the ID pass for their boxes"),
                 appearance: str = typer.Option("noon", "--appearance",
                                                help="a preset name, e.g. carla-like")) -> None:
    """Camera frames per second at 640x480, full town scene, readback included."""
    _at_least("--runs", runs, 1)
    _choice("--traffic", traffic, ("none", "light", "busy"))
    from whydrive.sensors.appearance import PRESETS
    from whydrive.sensors.camera import benchmark_fps

    _choice("--appearance", appearance, tuple(PRESETS))
    out = benchmark_fps(runs=runs, traffic=None if traffic == "none" else traffic,
                        appearance=appearance)
    out["appearance"] = appearance
    typer.echo(json.dumps(out))


@bench_app.command("vqa")
def bench_vqa(model: list[Path] = typer.Option(None, "--model", show_default="models/vqa-town01",
                                              help="checkpoint dir(s); default: the committed "
                                                   "explainer"),
              as_json: bool = typer.Option(True, "--json/--no-json"),
              runs: int = typer.Option(60, "--runs")) -> None:
    """VQA latency, one frame + one question, batch 1, preprocessing included."""
    _at_least("--runs", runs, 1)
    models = list(model) if model else [_vqa_dir(None)]
    for m in models:  # all of them before the first (long) measurement
        _vqa_checkpoint(m)
    from whydrive.bench.vqa import vqa_latency

    for m in models:
        try:
            typer.echo(json.dumps(vqa_latency(m, runs=runs)))
        except ValueError as e:
            _fail(str(e))
