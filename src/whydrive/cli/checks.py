"""Checking inputs: each bad flag or path refused in one line before work starts."""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, NoReturn

import typer

from whydrive.paths import new_top

MAX_FRAME_SIDE = 8192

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


@contextmanager
def _removed_on_failure(path: Path | None, keep: Callable[[], bool] | None = None
                        ) -> Iterator[None]:
    """If the body fails, remove what it made of `path` when `path` did not exist before
    (and `keep()` is not true: something worth resuming), so a failed command leaves no
    new, half-written output."""
    top = None if path is None else new_top(path)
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


def _agent(model: Path, shield: bool = True):
    """The driver of an agent directory (`load_agent_policy`), or the one-line error."""
    from whydrive.agent.policy import load_agent_policy

    try:
        return load_agent_policy(model, shield=shield)
    except ValueError as e:
        _fail(str(e))


def _default_agent(traffic: str = "none") -> Path:
    """Where the agent a command drives with when none is named loads from
    (`drivelog.drive_config.default_agent`, as `whydrive drive` records it)."""
    from whydrive.drivelog.drive_config import agent_path, default_agent

    return agent_path(default_agent(traffic))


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
    from whydrive.vqa.checkpoint import load_checkpoint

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


def _torch_setup() -> None:
    # Denormal floats slow CPU inference many times over in attention's small weights.
    import torch

    torch.set_flush_denormal(True)
