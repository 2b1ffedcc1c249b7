"""`whydrive drive` and `whydrive dataset`: recording drives, building and importing datasets."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from whydrive.cli.app import TOWN_HELP, app, dataset_app
from whydrive.cli.checks import (
    _at_least,
    _choice,
    _drive_log,
    _fail,
    _frame_size,
    _is_dataset,
    _out_dir,
    _removed_on_failure,
    _seed,
    _within,
)


@app.command("drive")
def drive(town: str = typer.Option("town01", "--town", help=TOWN_HELP),
          driver: str = typer.Option("agent", "--driver", help="agent or expert"),
          model: str = typer.Option(None, "--model", show_default="models/agent-town01; "
                                    "in traffic models/agent-traffic",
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
                                         help="random (per episode), wide (random, spread "
                                              "wider: road lines, sky, camera mount) or a "
                                              "preset name"),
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
                                           "the actors in view and the causes"),
          far_signals: bool | None = typer.Option(None, "--far-signals/--no-far-signals",
                                                  show_default="on in traffic",
                                                  help="in traffic: each light also has a "
                                                       "head across the junction, seen "
                                                       "from the stop line"),
          pedestrians: int = typer.Option(None, "--pedestrians", show_default="the preset's",
                                          help="in traffic: how many walk (SUMO's)"),
          jaywalkers: int = typer.Option(None, "--jaywalkers", show_default="the preset's",
                                         help="in traffic: how many walkers also cross "
                                              "mid-block (more of them: more pedestrian "
                                              "causes to learn from)")
          ) -> None:
    """Record drives: the camera's frames (an H.264 video per episode, or JPEG files), every
    step's truth, the car's longitudinal action and, where it stops, slows or starts, why (by
    intervention on the driver's own policy). Rerunning the same command resumes an
    interrupted drive; --ray runs the episodes on a Ray cluster."""
    from whydrive.drivelog.drive_config import (
        CAMERA_FPS,
        DriveConfig,
        default_agent,
    )
    from whydrive.drivelog.record import DriveFailed, record_drives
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
    _choice("--appearance", appearance, ("random", "wide", *PRESETS))
    _choice("--traffic", traffic, ("none", "light", "busy"))
    if far_signals and traffic == "none":
        _fail("--far-signals with --traffic none; expected --traffic light or busy (the far "
              "heads are the traffic lights')")
    for flag, count in (("--pedestrians", pedestrians), ("--jaywalkers", jaywalkers)):
        if count is not None:
            if traffic == "none":
                _fail(f"{flag} with --traffic none; expected --traffic light or busy (it "
                      f"changes the preset's count)")
            _at_least(flag, count, 0)
    if far_signals is None:
        # On by default in traffic: a car stopped at its line has the near-side head above
        # its view, so without the far one 7% of red-light cause frames show their light
        # (README, "Far-side heads"); with it all do. DriveConfig's own default stays off,
        # so logs recorded before the flag read as they were recorded.
        far_signals = traffic != "none"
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
        model = default_agent(traffic)
    cfg = DriveConfig(town=town, driver=driver, model=model if driver == "agent" else None,
                      routes=routes, seed=seed, width=width, height=height,
                      appearance=appearance, frames=frames, fps=fps, route_max_m=route_max_m,
                      traffic=traffic, far_signals=far_signals,
                      pedestrians=pedestrians, jaywalkers=jaywalkers)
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
                      "beside each sample (default 0.3)"),
                  counterfactual: int = typer.Option(
                      0, "--counterfactual", help="scene protocol: training frames whose "
                      "cause is an actor or a red light, added again re-rendered without "
                      "it (its cause asked again of the driver's policy)"),
                  counterfactual_rounds: int = typer.Option(
                      4, "--counterfactual-rounds", help="scene protocol: rounds in which "
                      "causes short of their even share of counterfactual frames draw "
                      "again (1: one draw)"),
                  train_majority_slack: float = typer.Option(
                      None, "--train-majority-slack", help="scene protocol: how far above "
                      "even a training family's most common answer may rise (default 0.05; "
                      "test splits keep 0.05)"),
                  train_cause_share: float = typer.Option(
                      None, "--train-cause-share", help="scene protocol: share of the "
                      "training frames drawn from those that ask for a cause (default 0.4, "
                      "which the test split keeps)"),
                  balance_counterfactual: bool = typer.Option(
                      False, "--balance-counterfactual", help="scene protocol: size the "
                      "training cause family with the counterfactual frames' answers "
                      "counted in, so their \"nothing\" cannot stay its majority"),
                  nothing_at_light: bool = typer.Option(
                      False, "--nothing-at-light", help="scene protocol: training "
                      "\"nothing\" cause answers point at the light head where it is seen "
                      "whole and green (counterfactual frames' red light switched green "
                      "too)")) -> None:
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
    if counterfactual < 0 or (counterfactual and protocol != "scene"):
        _fail(f"--counterfactual is {counterfactual}, expected 0, or a number of frames with "
              f"--protocol scene")
    if not 1 <= counterfactual_rounds <= 20:
        _fail(f"--counterfactual-rounds is {counterfactual_rounds}, expected 1 to 20")
    if train_majority_slack is not None:
        if protocol != "scene":
            _fail(f"--train-majority-slack is for --protocol scene (it balances the scene "
                  f"families); the {protocol} protocol has its own split")
        _within("--train-majority-slack", train_majority_slack, 0.0, 0.5)
    if (train_cause_share is not None or balance_counterfactual or nothing_at_light) \
            and protocol != "scene":
        _fail(f"--train-cause-share, --balance-counterfactual and --nothing-at-light are "
              f"for --protocol scene (its cause family); the {protocol} protocol has no "
              f"cause questions")
    if train_cause_share is not None:
        _within("--train-cause-share", train_cause_share, 0.0, 1.0)
    if balance_counterfactual and not counterfactual:
        _fail("--balance-counterfactual needs --counterfactual N (it counts their answers "
              "in the cause family)")
    if prev_offset is not None and not 0 < prev_offset <= 10:
        _fail(f"--prev-offset is {prev_offset}, expected more than 0 and at most 10 seconds")
    for d in drives:
        _drive_log(d)
    _out_dir("--out", out, "dataset", _is_dataset)
    if any(out.resolve() == d.resolve() for d in drives):
        _fail(f"--out {out} is one of the --drives; expected a directory of its own")
    kw = {k: v for k, v in (("prev_offset_s", prev_offset),
                            ("boundary_extra", boundary_extra),
                            ("train_majority_slack", train_majority_slack),
                            ("train_cause_frame_share", train_cause_share)) if v is not None}
    if balance_counterfactual:
        kw["balance_counterfactual"] = True
    if nothing_at_light:
        kw["nothing_points_at_light"] = True
    if counterfactual:
        kw["counterfactual"] = counterfactual
        kw["counterfactual_rounds"] = counterfactual_rounds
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
