"""`whydrive <stage> <verb>`: parse, check the inputs, call one stage function, print.

Every bad input is refused before work starts with one line on stderr, `error: <sentence
naming the file or flag and what was expected>`, and exit status 2; a refused command
leaves no new output directory behind and changes nothing already written. Checks of
things that are loaded (towns, drives, datasets, checkpoints, logs, images) live in the
library functions that load them, which raise ValueError; this module turns that into the
line. Heavy stages are imported inside their commands, so `whydrive --help` stays fast.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, NoReturn

import typer
from typer.core import TyperGroup

try:  # typer >= 0.20 vendors click; older ones use it
    from typer._click import exceptions as _click_errors
except ImportError:  # pragma: no cover
    from click import exceptions as _click_errors


class _OneLineErrors(TyperGroup):
    """Usage errors (a missing option, a value of the wrong type, an unknown option) as the
    same one line as every other bad input, instead of click's usage box."""

    def main(self, args: Any = None, prog_name: str | None = None,
             complete_var: str | None = None, standalone_mode: bool = True,
             **extra: Any) -> Any:
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        try:
            rv = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except _click_errors.NoArgsIsHelpError:
            # `whydrive town` alone: the help, shown as typer shows it (no side effects).
            return super().main(args, prog_name, complete_var, standalone_mode=True, **extra)
        except _click_errors.UsageError as e:
            see = f" (see '{e.ctx.command_path} --help')" if e.ctx is not None else ""
            _error_line(f"{e.format_message()}{see}")
            sys.exit(e.exit_code)
        except _click_errors.ClickException as e:
            _error_line(e.format_message())
            sys.exit(e.exit_code)
        except typer.Abort:
            typer.echo("Aborted!", err=True)
            sys.exit(1)
        sys.exit(rv if isinstance(rv, int) else 0)


app = typer.Typer(no_args_is_help=True, add_completion=False, cls=_OneLineErrors,
                  help="whydrive: explain what a self-driving car does and why.")
town_app = typer.Typer(no_args_is_help=True, help="Towns: show, view, export, stats.")
driver_app = typer.Typer(no_args_is_help=True, help="Drivers: evaluate the expert or the agent.")
agent_app = typer.Typer(no_args_is_help=True, help="The DDPG agent: train.")
bench_app = typer.Typer(no_args_is_help=True, help="Measured figures, printed as JSON.")
vqa_app = typer.Typer(no_args_is_help=True, help="VQA: train, evaluate, ask.")
log_app = typer.Typer(no_args_is_help=True,
                      help="The forensic log: show, verify, export, key.")
dataset_app = typer.Typer(no_args_is_help=True, help="Datasets: build from drives, import VQA-AD.")
app.add_typer(town_app, name="town")
app.add_typer(driver_app, name="driver")
app.add_typer(agent_app, name="agent")
app.add_typer(bench_app, name="bench")
app.add_typer(dataset_app, name="dataset")
app.add_typer(vqa_app, name="vqa")
app.add_typer(log_app, name="log")

TOWN_HELP = "town01, town02, a town .json file, or generated:SEED[:COLSxROWS]"
MAX_FRAME_SIDE = 8192


# ---- checking inputs ----------------------------------------------------------------------


def _error_line(msg: str) -> None:
    # One line whatever the message holds: a library's reason may carry a newline.
    typer.secho("error: " + " ".join(str(msg).split()), fg=typer.colors.RED, err=True)


def _fail(msg: str, code: int = 2) -> NoReturn:
    _error_line(msg)
    raise typer.Exit(code)


def _at_least(flag: str, value: float, low: float) -> None:
    if value < low:
        _fail(f"{flag} is {value}, expected {low} or more")


def _within(flag: str, value: float, low: float, high: float, high_open: bool = False) -> None:
    if not (low <= value < high if high_open else low <= value <= high):
        _fail(f"{flag} is {value}, expected {low} to {high}" + (" (exclusive)" if high_open
                                                                 else ""))


def _choice(flag: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        _fail(f"{flag} is {value!r}, expected {', '.join(choices[:-1])} or {choices[-1]}")


def _seed(seed: int) -> None:
    _at_least("--seed", seed, 0)  # numpy's generators refuse negative seeds


def _frame_size(width: int, height: int) -> None:
    _within("--width", width, 1, MAX_FRAME_SIDE)
    _within("--height", height, 1, MAX_FRAME_SIDE)


def _existing_ancestor(path: Path) -> Path:
    for p in (path, *path.parents):
        if p.exists():
            return p
    return Path(".")


def _writable_place(flag: str, path: Path, into: Path) -> None:
    """`into`, the directory that writing `path` writes into (or its nearest existing
    parent, where it is still to be made), is a writable directory."""
    anc = _existing_ancestor(into)
    if not anc.is_dir():
        _fail(f"{flag} {path}: {anc} is a file, so nothing can be written under it")
    if not os.access(anc, os.W_OK | os.X_OK):
        _fail(f"{flag} {path}: {anc} is not writable")


def _out_dir(flag: str, path: Path, kind: str | None = None,
             is_kind: Callable[[Path], bool] | None = None) -> None:
    """`path` can be written as an output directory; with `is_kind`, an existing non-empty
    directory must be one of `kind` (written into again) and not something else."""
    if path.exists() and not path.is_dir():
        _fail(f"{flag} {path}: is a file; expected a directory to write into")
    _writable_place(flag, path, path)
    if is_kind is not None and path.is_dir() and any(path.iterdir()) and not is_kind(path):
        _fail(f"{flag} {path}: holds files but no {kind}; expected a new, empty or {kind} "
              f"directory")


def _out_file(flag: str, path: Path, suffixes: tuple[str, ...] = ()) -> None:
    if path.is_dir():
        _fail(f"{flag} {path}: is a directory; expected a file to write")
    if suffixes and path.suffix.lower() not in suffixes:
        _fail(f"{flag} {path}: expected a file name ending in {', '.join(suffixes)}")
    _writable_place(flag, path, path.parent)


def _new_top(path: Path) -> Path | None:
    """The outermost of `path` and its parents that does not exist yet (None: it exists)."""
    top = None
    for p in (path, *path.parents):
        if p.exists():
            break
        top = p
    return top


@contextmanager
def _removed_on_failure(path: Path | None, keep: Callable[[], bool] | None = None
                        ) -> Iterator[None]:
    """If the body fails, remove what it made of `path` when `path` did not exist before
    (and `keep()` is not true: something worth resuming), so a failed command leaves no
    new, half-written output."""
    top = None if path is None else _new_top(path)
    try:
        yield
    except BaseException:
        if top is not None and top.exists() and not (keep is not None and keep()):
            if top.is_dir():
                shutil.rmtree(top, ignore_errors=True)
            else:
                top.unlink(missing_ok=True)
        raise


def _town(name: str):
    from whydrive.world.town import Town

    try:
        return Town.named(name)
    except (ValueError, FileNotFoundError) as e:
        _fail(str(e))


def _agent(model: Path):
    """The driver of an agent directory (`load_agent_policy`), or the one-line error."""
    from whydrive.agent.policy import load_agent_policy

    try:
        return load_agent_policy(model)
    except ValueError as e:
        _fail(str(e))


def _default_agent() -> Path:
    from whydrive import paths

    return paths.AGENT_DIR


def _vqa_dir(model: Path | None, flag: str = "--model", scene: bool = False) -> Path:
    """`model`, or the committed explainer (`whydrive.paths.VQA_DIR`; the scene explainer
    `SCENE_VQA_DIR` with `scene`) when it is not given; refused with how to get one when
    that is not there."""
    from whydrive import paths

    if model is not None:
        return model
    default = paths.SCENE_VQA_DIR if scene else paths.VQA_DIR
    if not (default / "model.pt").is_file():
        _fail(f"{flag} not given and the committed explainer {default} is not there (no "
              f"model.pt): train one with `whydrive vqa train --model strong --data DATASET "
              f"--out {default}`, or give {flag} DIR")
    return default


def _vqa_checkpoint(model: Path) -> dict:
    from whydrive.vqa.train import load_checkpoint

    try:
        return load_checkpoint(model)[1]
    except ValueError as e:
        _fail(str(e))


def _explainer(model: Path):
    from whydrive.vqa.explainer import Explainer

    try:
        return Explainer(model)
    except ValueError as e:
        _fail(str(e))


def _drive_log(path: Path, flag: str = "--drives"):
    """A drive log with at least one finished episode whose table reads."""
    from whydrive.drivelog.reader import DriveLog

    try:
        log = DriveLog(path)
        if not log.episodes:
            _fail(f"{flag} {path}: the drive log has no finished episode; expected a drive "
                  f"recorded by `whydrive drive` (rerun it to finish)")
    except ValueError as e:
        _fail(str(e))
    return log


def _split_rows(data: Path, split: str) -> list[dict[str, str]]:
    from whydrive.dataset.layout import read_split_rows

    try:
        return read_split_rows(data, split)
    except ValueError as e:
        _fail(str(e))


def _is_dataset(path: Path) -> bool:
    from whydrive.dataset.layout import read_dataset_info

    try:
        return bool(read_dataset_info(path))
    except ValueError:
        return False


def _image(path: Path, where: str = "") -> Any:
    from whydrive.vqa.encoders import load_rgb

    try:
        return load_rgb(path)
    except ValueError as e:
        _fail(f"{where}: {e}" if where else str(e))


# ---- town ---------------------------------------------------------------------------------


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


# ---- drivers ------------------------------------------------------------------------------


@driver_app.command("eval")
def driver_eval(driver: str = typer.Option("expert", "--driver", help="expert or agent"),
                model: Path = typer.Option(None, "--model", show_default="models/agent-town01",
                                           help="agent checkpoint directory"),
                town: str = typer.Option("town01", "--town", help=TOWN_HELP),
                routes: int = typer.Option(100, "--routes"),
                seed: int = typer.Option(0, "--seed"),
                traffic: str = typer.Option("none", "--traffic",
                                            help="none, light or busy: SUMO's cars, parked "
                                                 "cars, pedestrians and lights"),
                as_json: bool = typer.Option(False, "--json", help="print JSON only")) -> None:
    """Drive N random routes and report success, departures, collisions and mean speed;
    in traffic also collisions by class, red-light violations, time over the speed limit,
    time stopped and the largest lateral acceleration."""
    _choice("--driver", driver, ("expert", "agent"))
    _at_least("--routes", routes, 1)
    _seed(seed)
    _choice("--traffic", traffic, ("none", "light", "busy"))
    the_town = _town(town)
    from whydrive.agent.evaluate import evaluate_driver
    from whydrive.config import EnvConfig

    if driver == "expert":
        from whydrive.agent.expert import expert_policy as make_policy
    else:
        # An agent trained without traffic reads the paper's state alone (AgentDriver).
        make_policy = _agent(model or _default_agent())
    from rich.progress import Progress

    with Progress(transient=True, disable=as_json) as prog:
        task = prog.add_task(f"{driver} on {town}", total=routes)
        try:
            result = evaluate_driver(the_town, make_policy, routes, seed,
                                     EnvConfig(traffic=traffic),
                                     progress=lambda k, res: prog.advance(task))
        except ValueError as e:  # e.g. an agent trained for another env
            _fail(str(e))
    result["driver"] = driver
    typer.echo(json.dumps(result))


# ---- agent --------------------------------------------------------------------------------


@agent_app.command("train")
def agent_train(town: str = typer.Option("town01", "--town", help=TOWN_HELP),
                episodes: int = typer.Option(500, "--episodes"),
                seed: int = typer.Option(0, "--seed"),
                out: Path = typer.Option(Path("runs/agent"), "--out"),
                resume: bool = typer.Option(False, "--resume",
                                            help="continue from the checkpoint in --out"),
                traffic: str = typer.Option("none", "--traffic",
                                            help="none, light or busy: train in traffic "
                                                 "(the observation adds the hazards)"),
                init: Path = typer.Option(None, "--init",
                                          help="agent directory to start from (its weights "
                                               "for the paper's state)"),
                learning_starts: int = typer.Option(None, "--learning-starts",
                                                    help="random warm-up steps (default "
                                                         "1000; 0 with --init or demos)"),
                demo_steps: int = typer.Option(0, "--demo-steps",
                                               help="expert steps put in the replay buffer "
                                                    "first (DDPG from demonstrations)"),
                bc_steps: int = typer.Option(0, "--bc-steps",
                                             help="actor steps fitting the demonstrations"),
                critic_warmup_steps: int = typer.Option(0, "--critic-warmup-steps",
                                                        help="critic-only steps on the "
                                                             "demonstrations"),
                noise_sigma: float = typer.Option(0.2, "--noise-sigma",
                                                  help="exploration noise std"),
                bc_alpha: float = typer.Option(0.0, "--bc-alpha",
                                               help="with demos: TD3+BC's actor loss "
                                                    "(2.5), 0 for DDPG's")) -> None:
    """Train the DDPG agent (the paper's hyper-parameters) on random routes."""
    from whydrive.agent.train import (
        AGENT_JSON,
        TRAIN_STATE,
        AgentConfig,
        TrainingInterrupted,
        train_agent,
    )

    if town == "town02":
        _fail("--town town02 is the test town; nothing trains on it")
    _at_least("--episodes", episodes, 1)
    _seed(seed)
    _town(town)
    _out_dir("--out", out)
    if resume and not (out / TRAIN_STATE).is_file():
        _fail(f"--out {out}: no checkpoint ({TRAIN_STATE}) to resume from; leave out --resume "
              f"to start a new run")
    if not resume and (out / AGENT_JSON).exists():
        _fail(f"--out {out}: already holds a training run; add --resume to continue it or "
              f"choose another directory")
    if not resume and out.is_dir() and any(out.iterdir()):
        _fail(f"--out {out}: holds files but no training run; expected a new or empty "
              f"directory")
    _choice("--traffic", traffic, ("none", "light", "busy"))
    if init is not None:
        _agent(init)  # refuses anything that is not an agent directory, in one line
    starts = learning_starts if learning_starts is not None else (
        0 if init or demo_steps else 1000)
    _at_least("--learning-starts", starts, 0)
    for flag, v in (("--demo-steps", demo_steps), ("--bc-steps", bc_steps),
                    ("--critic-warmup-steps", critic_warmup_steps)):
        _at_least(flag, v, 0)
    try:
        config = AgentConfig(town=town, episodes=episodes, seed=seed, traffic=traffic,
                             init_from=str(init) if init else None, learning_starts=starts,
                             demo_steps=demo_steps, bc_steps=bc_steps,
                             critic_warmup_steps=critic_warmup_steps,
                             noise_sigma=noise_sigma, bc_alpha=bc_alpha)
    except ValueError as e:
        _fail(str(e))
    # A run that wrote a checkpoint is kept, failed or not: it can be resumed.
    with _removed_on_failure(out, keep=lambda: (out / TRAIN_STATE).exists()):
        try:
            path = train_agent(config, out, resume=resume)
        except TrainingInterrupted as e:
            typer.echo(str(e), err=True)
            raise typer.Exit(130) from None
        except (ValueError, FileExistsError, FileNotFoundError) as e:
            _fail(str(e))
    typer.echo(f"checkpoint in {path}")


# ---- drives and datasets ------------------------------------------------------------------


@app.command("drive")
def drive(town: str = typer.Option("town01", "--town", help=TOWN_HELP),
          driver: str = typer.Option("agent", "--driver", help="agent or expert"),
          model: str = typer.Option(None, "--model", show_default="models/agent-town01",
                                    help="agent checkpoint directory"),
          routes: int = typer.Option(10, "--routes"),
          seed: int = typer.Option(0, "--seed"),
          out: Path = typer.Option(..., "--out", help="drive log directory"),
          workers: int = typer.Option(1, "--workers", help="parallel drive processes"),
          ray: str = typer.Option(None, "--ray",
                                  help="run each episode as a task on Ray: auto (the cluster "
                                       "on this machine, else a local one) or a cluster's "
                                       "address; --out must be on a path every node mounts"),
          width: int = typer.Option(640, "--width"),
          height: int = typer.Option(480, "--height"),
          appearance: str = typer.Option("random", "--appearance",
                                         help="random (per episode) or a preset name"),
          frames: str = typer.Option(None, "--frames", show_default="video",
                                     help="how frames are stored: video (one H.264 MP4 per "
                                          "episode), jpeg (a file per frame) or both"),
          video: bool = typer.Option(True, "--video/--no-video",
                                     help="--no-video: the same as --frames jpeg"),
          fps: int = typer.Option(30, "--fps", help="camera frames per second (30, 15, 10)"),
          route_max_m: float = typer.Option(2000.0, "--route-max-m"),
          traffic: str = typer.Option("none", "--traffic",
                                      help="none, light or busy: SUMO's cars, parked cars, "
                                           "pedestrians and lights; frames then also record "
                                           "the actors in view and the causes")) -> None:
    """Record drives: the camera's frames (an H.264 video per episode, or JPEG files), every
    step's truth, the car's longitudinal action and, where it stops, slows or starts, why (by
    intervention on the driver's own policy). Rerunning the same command resumes an
    interrupted drive; --ray runs the episodes on a Ray cluster."""
    from whydrive.drivelog.record import (
        CAMERA_FPS,
        DEFAULT_AGENT,
        DriveConfig,
        DriveFailed,
        record_drives,
    )
    from whydrive.sensors.appearance import PRESETS

    _choice("--driver", driver, ("agent", "expert"))
    _at_least("--routes", routes, 1)
    _seed(seed)
    _at_least("--workers", workers, 1)
    if ray is not None and not ray.strip():
        _fail("--ray is empty, expected auto or a Ray cluster's address (host:port)")
    if ray is not None and workers != 1:
        _fail(f"--workers is {workers} with --ray; expected one or the other (on Ray the "
              f"cluster's CPUs run the episodes)")
    _frame_size(width, height)
    if fps not in CAMERA_FPS:
        _fail(f"--fps is {fps}, expected one of {', '.join(map(str, CAMERA_FPS))} (a whole "
              f"number of 30 Hz physics ticks per frame)")
    _choice("--appearance", appearance, ("random", *PRESETS))
    _choice("--traffic", traffic, ("none", "light", "busy"))
    if frames is None:
        frames = "video" if video else "jpeg"
    else:
        _choice("--frames", frames, ("video", "jpeg", "both"))
        if not video and frames != "jpeg":
            _fail(f"--frames {frames} with --no-video; expected one of them (--no-video "
                  f"means --frames jpeg)")
    if frames != "jpeg" and (width % 2 or height % 2):
        _fail(f"--width {width} --height {height}: H.264 video needs an even width and "
              f"height; expected even sides, or --frames jpeg")
    min_m = DriveConfig.route_min_m
    if route_max_m <= min_m:
        _fail(f"--route-max-m is {route_max_m}, expected more than the shortest route, "
              f"{min_m:g} m")
    _out_dir("--out", out)
    if driver == "agent" and model is None:
        # Recorded as typed (a drive resumes only under an identical config); loaded from
        # the committed agent when the working directory has no models/ folder.
        model = DEFAULT_AGENT
    cfg = DriveConfig(town=town, driver=driver, model=model if driver == "agent" else None,
                      routes=routes, seed=seed, width=width, height=height,
                      appearance=appearance, frames=frames, fps=fps, route_max_m=route_max_m,
                      traffic=traffic)
    try:
        result = record_drives(cfg, out, workers=workers, ray=ray)
    except ValueError as e:
        _fail(str(e))
    except DriveFailed as e:  # not a bad input: the inputs were checked, a worker broke
        _fail(str(e), code=1)
    typer.echo(json.dumps(result))


@dataset_app.command("build")
def dataset_build(drives: list[Path] = typer.Option(..., "--drives", help="drive log dirs"),
                  protocol: str = typer.Option("paper", "--protocol",
                                               help="paper, neutral, premise or scene (drives "
                                                    "in traffic: many questions a frame)"),
                  out: Path = typer.Option(..., "--out"),
                  size: str = typer.Option("paper", "--size", help="paper or a frame count"),
                  seed: int = typer.Option(0, "--seed"),
                  boundary_extra: float = typer.Option(
                      None, "--boundary-extra", help="extra training frames from the last "
                      "0.5 s of maneuvers, as a share of each category's (default 0.4; not "
                      "used by --size paper)"),
                  prev_offset: float = typer.Option(
                      None, "--prev-offset", help="seconds back to the previous frame kept "
                      "beside each sample (default 0.3)")) -> None:
    """Cut drives into safe maneuver segments, sample frames, ask and answer."""
    from whydrive.dataset.build import BuildConfig, build_dataset
    from whydrive.dataset.protocols import PROTOCOLS
    from whydrive.world.maneuver import MANEUVERS

    _choice("--protocol", protocol, (*PROTOCOLS, "scene"))
    _seed(seed)
    if protocol == "scene" and size == "paper":
        _fail("--size is paper, expected a number of frames (the scene protocol has no "
              "paper split)")
    # At 3 frames per category the 80/20 split leaves every category a test frame.
    least = 3 * len(MANEUVERS)
    if size != "paper" and not (size.isdigit() and int(size) >= least):
        _fail(f"--size is {size!r}, expected paper or a number of frames of at least {least} "
              f"(3 per category)")
    if boundary_extra is not None:
        _within("--boundary-extra", boundary_extra, 0.0, 10.0)
    if prev_offset is not None and not 0 < prev_offset <= 10:
        _fail(f"--prev-offset is {prev_offset}, expected more than 0 and at most 10 seconds")
    for d in drives:
        _drive_log(d)
    _out_dir("--out", out, "dataset", _is_dataset)
    if any(out.resolve() == d.resolve() for d in drives):
        _fail(f"--out {out} is one of the --drives; expected a directory of its own")
    kw = {k: v for k, v in (("prev_offset_s", prev_offset),
                            ("boundary_extra", boundary_extra)) if v is not None}
    with _removed_on_failure(out):
        try:
            card = build_dataset(drives, out, BuildConfig(protocol=protocol, size=size,
                                                          seed=seed, **kw))
        except ValueError as e:
            _fail(str(e))
    typer.echo(json.dumps({"out": str(out), **card}))


@dataset_app.command("import-vqa-ad")
def dataset_import(csv_file: Path = typer.Argument(..., help="VQA-AD annotation CSV"),
                   images: Path = typer.Option(..., "--images", help="folder of the frames"),
                   out: Path = typer.Option(..., "--out"),
                   protocol: str = typer.Option("paper", "--protocol"),
                   split: str = typer.Option("all", "--split")) -> None:
    """Import the paper authors' annotation format as a whydrive dataset split."""
    from whydrive.dataset.layout import check_split_name
    from whydrive.dataset.protocols import PROTOCOLS
    from whydrive.dataset.vqa_ad import import_vqa_ad

    _choice("--protocol", protocol, PROTOCOLS)
    try:
        check_split_name(split)
    except ValueError as e:
        _fail(f"--split: {e}")
    if not csv_file.is_file():
        _fail(f"{csv_file}: no such file; expected the VQA-AD annotation CSV")
    if not images.is_dir():
        _fail(f"--images {images}: not a directory; expected the folder of the frames")
    _out_dir("--out", out, "dataset", _is_dataset)
    with _removed_on_failure(out):
        try:
            card, report = import_vqa_ad(csv_file, images, out, protocol=protocol, split=split)
        except ValueError as e:
            _fail(str(e))
    for r in report.rejected:
        typer.secho(f"{csv_file}:{r['line']}: rejected: {r['reason']}", err=True,
                    fg=typer.colors.YELLOW)
    typer.echo(json.dumps({"rows": report.rows, "imported": report.imported,
                           "rejected": len(report.rejected), "out": str(out)}))


# ---- VQA ----------------------------------------------------------------------------------


def _torch_setup() -> None:
    import torch

    torch.set_flush_denormal(True)


MODEL_KINDS = ("paper", "strong")
IMAGE_ENCODERS = ("efficientnet-lite2", "efficientnet-lite0", "vgg19")
MIN_INPUT_SIDE = 32
"""The image encoders' stride: a smaller input gives no grid cell."""


def _is_checkpoint_dir(path: Path) -> bool:
    return (path / "model.pt").is_file()


@vqa_app.command("train")
def vqa_train(data: Path = typer.Option(..., "--data", help="dataset directory"),
              model: str = typer.Option("paper", "--model", help="paper or strong"),
              out: Path = typer.Option(..., "--out"),
              split: str = typer.Option("train", "--split"),
              seed: int = typer.Option(0, "--seed"),
              epochs: int = typer.Option(None, "--epochs", help="most epochs (default: "
                                         "strong on a scene dataset 12, else 60)"),
              image_encoder: str = typer.Option(None, "--image-encoder",
                                                help="efficientnet-lite0 (strong's default), "
                                                     "efficientnet-lite2 (paper's) or vgg19"),
              vgg_weights: Path = typer.Option(None, "--vgg-weights",
                                               help="local torchvision vgg19 state dict"),
              image_swap: float = typer.Option(
                  None, "--image-swap", help="share of training questions paired with another "
                  "frame's image; default 0.5 for the paper protocol (its questions fix the "
                  "answer), else 0"),
              lr: float = typer.Option(None, "--lr", help="Adam learning rate (default: "
                                       "strong 3e-4, paper 1e-3)"),
              patience: int = typer.Option(None, "--patience", help="epochs without a better "
                                           "validation loss before stopping (default: strong "
                                           "2, paper 8)"),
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
                                          "strong 3, paper 1)")) -> None:
    """Train a VQA model on a dataset split (validation: whole segments; early stopping).
    The strong model's defaults are the faithful recipe (README)."""
    _choice("--model", model, MODEL_KINDS)
    _seed(seed)
    if epochs is not None:
        _at_least("--epochs", epochs, 1)
    if members is not None:
        _at_least("--members", members, 1)
    if lr is not None and not 0 < lr <= 1:
        _fail(f"--lr is {lr}, expected a learning rate above 0 and at most 1")
    if patience is not None:
        _at_least("--patience", patience, 0)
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
        kw["image_encoder"] = image_encoder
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
    _torch_setup()
    from whydrive.vqa.train import config_for, train_config_for, train_vqa

    with _removed_on_failure(out):
        try:
            ckpt = train_vqa(data, out, config_for(model, data, **kw),
                             train_config_for(model, data, split=split, seed=seed,
                                              epochs=epochs, members=members, lr=lr,
                                              patience=patience, image_swap=image_swap,
                                              point_weight=point_weight))
        except ValueError as e:
            _fail(str(e))
    epoch = ckpt["best_epoch"]
    if ckpt["members"] == 1:
        val = ckpt["history"][epoch].get("val_accuracy")
    else:
        val = [h[e].get("val_accuracy") for h, e in zip(ckpt["history"], epoch, strict=True)]
    typer.echo(json.dumps({"out": str(out), "best_epoch": epoch, "val_accuracy": val,
                           "temperature": ckpt["temperature"]}))


@vqa_app.command("evaluate")
def vqa_evaluate(model: Path = typer.Option(..., "--model", help="checkpoint directory"),
                 data: Path = typer.Option(..., "--data"),
                 split: str = typer.Option("test", "--split"),
                 out: Path = typer.Option(None, "--out", help="report directory"),
                 baselines: bool = typer.Option(True, "--baselines/--no-baselines"),
                 as_json: bool = typer.Option(False, "--json")) -> None:
    """Accuracy, per category (Table III), confusion, CI, ECE and baselines; a report."""
    _split_rows(data, split)
    if out is not None:
        _out_dir("--out", out)
    ckpt = _vqa_checkpoint(model)
    if baselines:
        # The baselines are trained on the model's own training split: check it now, not
        # after the model has been scored.
        from whydrive.dataset.layout import read_split_rows

        train_split = (ckpt.get("train_config") or {}).get("split", "train")
        try:
            read_split_rows(Path(str(ckpt.get("dataset"))), train_split)
        except ValueError as e:
            _fail(f"{model}: its baselines need the training data it names, and {e}; give "
                  f"--no-baselines to skip them")
    _torch_setup()
    from whydrive.vqa.evaluate import evaluate_vqa
    from whydrive.vqa.scene_eval import evaluate_scene, is_scene_dataset

    scene = is_scene_dataset(data)
    with _removed_on_failure(out):
        try:
            res = (evaluate_scene if scene else evaluate_vqa)(
                model, data, split, out, baselines=baselines, progress=not as_json)
        except ValueError as e:
            _fail(str(e))
    keys = ("n", "accuracy", "per_category", "confusion", "ci95", "ece", "baselines",
            "false_premise_corrected", "true_premise_answered")
    if scene:
        keys = ("n", "accuracy", "ci95", "ece", "per_family", "baselines", "cause_confusion",
                "grounding", "refusal", "per_town")
    typer.echo(json.dumps({k: res[k] for k in keys if k in res}))


@vqa_app.command("crossval")
def vqa_crossval(data: Path = typer.Option(..., "--data", help="dataset directory"),
                 model: str = typer.Option("strong", "--model", help="paper or strong"),
                 out: Path = typer.Option(..., "--out"),
                 split: str = typer.Option("all", "--split", help="split to fold"),
                 folds: int = typer.Option(5, "--folds"),
                 seed: int = typer.Option(0, "--seed"),
                 as_json: bool = typer.Option(False, "--json")) -> None:
    """K-fold cross-validation by segment (e.g. on the imported VQA-AD frames)."""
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
    _out_dir("--out", out)
    _torch_setup()
    from whydrive.vqa.crossval import cross_validate
    from whydrive.vqa.train import config_for, train_config_for

    with _removed_on_failure(out):
        try:
            res = cross_validate(data, out, config_for(model),
                                 train_config_for(model, data, seed=seed), split=split,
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


# ---- the dashboard and the forensic log ---------------------------------------------------

KEY_DEFAULT_HELP = "$WHYDRIVE_FORENSIC_KEY, else ~/.config/whydrive/forensic_ed25519.key"


@app.command("serve")
def serve_cmd(agent: str = typer.Option(None, "--agent", show_default="models/agent-town01",
                                        help="agent checkpoint dir, or 'expert'"),
              model: Path = typer.Option(None, "--model", show_default="models/vqa-town01",
                                         help="VQA checkpoint dir (default: the committed "
                                              "explainer; with --traffic the committed scene "
                                              "explainer, models/vqa-scene-town01)"),
              town: str = typer.Option("town02", "--town", help=TOWN_HELP),
              host: str = typer.Option("127.0.0.1", "--host"),
              port: int = typer.Option(8000, "--port"),
              db: Path = typer.Option(Path("forensic.db"), "--db"),
              drive: Path = typer.Option(None, "--drive", help="a recorded drive to replay"),
              key: Path = typer.Option(None, "--key", show_default=KEY_DEFAULT_HELP,
                                       help="the log's Ed25519 signing key (made on first "
                                            "start, mode 0600)"),
              checkpoint_every: int = typer.Option(100, "--checkpoint-every",
                                                   help="sign the log every N records (and "
                                                        "at shutdown)"),
              witness_out: Path = typer.Option(None, "--witness-out",
                                               help="append each signed head to this file "
                                                    "(keep it on another machine or disk)"),
              traffic: str = typer.Option("none", "--traffic",
                                          help="none, light or busy: lights, cars and "
                                               "pedestrians in the live drive (ask a scene "
                                               "model about them)")
              ) -> None:
    """The passenger dashboard: live view, questions and answers, signed forensic log."""
    _within("--port", port, 1, 65535)
    _choice("--traffic", traffic, ("none", "light", "busy"))
    _out_file("--db", db)
    _at_least("--checkpoint-every", checkpoint_every, 1)
    if key is not None and key.is_dir():
        _fail(f"--key {key}: is a directory; expected the signing key file")
    if witness_out is not None:
        _out_file("--witness-out", witness_out)
        if witness_out.exists() and db.exists() and witness_out.resolve() == db.resolve():
            _fail(f"--witness-out {witness_out} is the --db itself; expected another file")
    if drive is not None:
        from whydrive.drivelog.reader import DriveLog

        try:
            DriveLog(drive)
        except ValueError as e:
            _fail(f"--drive: {e}")
    model = _vqa_dir(model, scene=traffic != "none")
    _torch_setup()
    from whydrive.serve.app import serve

    try:
        # Port, log and town are checked first (cheap), then the models as they load.
        serve(agent or str(_default_agent()), model, town, host=host, port=port, db=db,
              drive=drive, key=key, checkpoint_every=checkpoint_every, witness=witness_out,
              traffic=traffic)
    except ValueError as e:
        _fail(f"--port: {e}" if str(e).startswith(("port ", "host ")) else str(e))


def _time(v: str | None, flag: str) -> float | None:
    if v is None:
        return None
    try:
        return float(v)
    except ValueError:
        from datetime import datetime

        try:
            return datetime.fromisoformat(v).timestamp()
        except ValueError:
            _fail(f"{flag} is {v!r}, expected unix seconds or an ISO time such as "
                  f"2024-05-01T12:00:00")


def _forensic_log(db: Path) -> None:
    from whydrive.serve.forensic import check_log

    try:
        check_log(db)
    except ValueError as e:
        _fail(f"--db {e}")


@log_app.command("show")
def log_show(db: Path = typer.Option(..., "--db"),
             t_from: str = typer.Option(None, "--from", help="unix seconds or ISO time"),
             t_to: str = typer.Option(None, "--to"),
             as_json: bool = typer.Option(False, "--json",
                                          help="every field, one JSON object a line")) -> None:
    """Records between two times: a table (time in UTC), or JSON lines with --json."""
    from whydrive.serve.forensic import show, table

    lo, hi = _time(t_from, "--from"), _time(t_to, "--to")
    _forensic_log(db)
    try:
        records = show(db, lo, hi)
    except ValueError as e:
        _fail(str(e))
    for line in ([json.dumps(rec) for rec in records] if as_json else table(records)):
        typer.echo(line)


@log_app.command("verify")
def log_verify(db: Path = typer.Option(..., "--db"),
               head: str = typer.Option(None, "--head", help="expected newest hash"),
               pubkey: Path = typer.Option(None, "--pubkey", show_default="<db>.pub",
                                           help="the public key to check signatures with: "
                                                "a copy you trust (`whydrive log key`)"),
               witness: Path = typer.Option(None, "--witness",
                                            help="the signed heads `serve --witness-out` "
                                                 "wrote")) -> None:
    """Check the hash chain and every checkpoint's signature (and the witness's heads); exit
    1 naming the first bad record or checkpoint, 2 for bad input."""
    from whydrive.serve.forensic import verify
    from whydrive.serve.signing import load_public_key, read_witness

    if head is not None and not re.fullmatch(r"[0-9a-f]{64}", head):
        _fail(f"--head is {head!r}, expected a record hash: 64 hexadecimal digits (lower "
              f"case), as `whydrive log verify` prints")
    for flag, path, check in (("--pubkey", pubkey, load_public_key),
                              ("--witness", witness, read_witness)):
        if path is not None:
            try:
                check(path)
            except ValueError as e:
                _fail(f"{flag} {e}")
    _forensic_log(db)
    try:
        ok, message = verify(db, expect_head=head, pubkey=pubkey, witness=witness)
    except ValueError as e:  # checkpoints, and no key to check them with
        _fail(str(e))
    typer.echo(message)
    if not ok:
        raise typer.Exit(1)


@log_app.command("key")
def log_key(key: Path = typer.Option(None, "--key", show_default=KEY_DEFAULT_HELP,
                                     help="the signing key `whydrive serve` uses")) -> None:
    """Print the public key (PEM) that verifies the logs this installation signs; keep a copy
    where whoever will verify a log can trust it."""
    from whydrive.serve.signing import default_key_path, fingerprint, load_key, public_pem

    path = key if key is not None else default_key_path()
    try:
        public = load_key(path).public_key()
    except ValueError as e:
        _fail(f"--key {e}")
    typer.echo(public_pem(public), nl=False)
    typer.echo(f"note: fingerprint {fingerprint(public)} (as `whydrive log verify` prints it)",
               err=True)


@log_app.command("export")
def log_export(db: Path = typer.Option(..., "--db"),
               fmt: str = typer.Option("jsonl", "--format", help="csv or jsonl"),
               out: Path = typer.Option(..., "--out")) -> None:
    """Export every record."""
    from whydrive.serve.forensic import EXPORT_FORMATS, export

    _choice("--format", fmt, EXPORT_FORMATS)
    _out_file("--out", out)
    if out.exists() and out.resolve() == db.resolve():
        _fail(f"--out {out} is the --db itself; expected another file")
    _forensic_log(db)
    with _removed_on_failure(out):
        try:
            n = export(db, fmt, out)
        except ValueError as e:
            _fail(str(e))
    typer.echo(f"wrote {n} records to {out}")


# ---- benchmarks ---------------------------------------------------------------------------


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
                                                  "and the ID pass for their boxes")) -> None:
    """Camera frames per second at 640x480, full town scene, readback included."""
    _at_least("--runs", runs, 1)
    _choice("--traffic", traffic, ("none", "light", "busy"))
    from whydrive.sensors.camera import benchmark_fps

    typer.echo(json.dumps(benchmark_fps(runs=runs,
                                        traffic=None if traffic == "none" else traffic)))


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


# ---- the demo -----------------------------------------------------------------------------


@app.command("demo")
def demo(out: Path = typer.Option(Path("out/demo"), "--out"),
         seed: int = typer.Option(0, "--seed")) -> None:
    """The end-to-end job on the embedded default (see README)."""
    _seed(seed)
    _out_dir("--out", out)
    from whydrive.demo import run_demo

    sys.exit(run_demo(out, seed))


if __name__ == "__main__":
    app()
