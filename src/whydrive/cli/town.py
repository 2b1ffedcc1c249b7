"""`whydrive town`: show, stats, export, view."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from whydrive.cli.app import TOWN_HELP, town_app
from whydrive.cli.checks import (
    _at_least,
    _choice,
    _fail,
    _frame_size,
    _out_file,
    _removed_on_failure,
    _seed,
    _town,
)


@town_app.command("show")
def town_show(name: str = typer.Argument(..., help=TOWN_HELP),
              out: Path = typer.Option(..., "--out", help="picture to write (PNG, SVG, PDF...)"),
              route: bool = typer.Option(False, "--route", help="draw a random route"),
              seed: int = typer.Option(0, "--seed", help="seed of the random route")) -> None:
    """Bird's-eye picture of a town, optionally with a route coloured by maneuver."""
    import numpy as np
    from matplotlib.figure import Figure

    _seed(seed)
    _out_file("--out", out, tuple("." + s for s in Figure().canvas.get_supported_filetypes()))
    from whydrive.sensors.birdseye import save_town_picture
    from whydrive.world.route import Route

    town = _town(name)
    try:
        r = Route.random(town, np.random.default_rng(seed)) if route else None
    except ValueError as e:
        _fail(str(e))
    with _removed_on_failure(out):
        out.parent.mkdir(parents=True, exist_ok=True)
        save_town_picture(town, out, r)
    typer.echo(f"wrote {out}" + (f" (route of {r.length:.0f} m)" if r else ""))


@town_app.command("stats")
def town_stats(name: str = typer.Argument(..., help=TOWN_HELP)) -> None:
    """Junctions, curves, road length, props and maneuvers of a town, as JSON."""
    typer.echo(json.dumps(_town(name).stats()))


@town_app.command("export")
def town_export(name: str = typer.Argument(..., help=TOWN_HELP),
                out: Path = typer.Option(..., "--out", help="town JSON file to write")) -> None:
    """Write a town as its versioned JSON file."""
    _out_file("--out", out)
    town = _town(name)
    with _removed_on_failure(out):
        town.save(out)
    typer.echo(f"wrote {out}")


@town_app.command("view")
def town_view(name: str = typer.Argument(..., help=TOWN_HELP),
              out: Path = typer.Option(..., "--out", help="image to write (PNG, JPEG...)"),
              seed: int = typer.Option(0, "--seed", help="seed of the random route"),
              at: float = typer.Option(0.0, "--at", help="metres along the route"),
              width: int = typer.Option(640, "--width"),
              height: int = typer.Option(480, "--height"),
              appearance: str = typer.Option(None, "--appearance", help="preset name"),
              traffic: str = typer.Option("none", "--traffic",
                                          help="none, light or busy: SUMO's cars, parked "
                                               "cars, pedestrians and lights, seeded by --seed")
              ) -> None:
    """Render the first-person camera frame at a point of a random route (in traffic: the
    ego stands there while the traffic runs a warm-up, then the frame shows it)."""
    import numpy as np
    from PIL import Image

    from whydrive.sensors.appearance import PRESETS
    from whydrive.world.route import Route

    _seed(seed)
    _frame_size(width, height)
    if appearance is not None:
        _choice("--appearance", appearance, tuple(PRESETS))
    _out_file("--out", out, tuple(sorted(Image.registered_extensions())))
    _at_least("--at", at, 0.0)
    _choice("--traffic", traffic, ("none", "light", "busy"))
    town = _town(name)
    try:
        route = Route.random(town, np.random.default_rng(seed))
    except ValueError as e:
        _fail(str(e))
    if at > route.length:
        _fail(f"--at is {at} m, expected 0 to {route.length:.1f} m (the length of route "
              f"--seed {seed} in {town.name})")
    from whydrive.sensors.camera import render_route_frame

    frame = render_route_frame(town, seed, at, width=width, height=height,
                               appearance=appearance,
                               traffic=None if traffic == "none" else traffic)
    with _removed_on_failure(out):
        out.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(frame).save(out)
    typer.echo(f"wrote {out}")
