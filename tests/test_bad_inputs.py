"""Every bad input to every command gets one line on stderr, `error: <sentence naming the file
or flag>`, exit status 2, no traceback, and leaves every file as it was (no new output
directory either).

The table (`tests/bad_input_rows.py`, in the workspace `tests/bad_input_workspace.py`
builds) runs in-process (typer's CliRunner); a few rows run the real `whydrive`
executable to show that no traceback reaches a terminal. One tiny strong checkpoint (64x96
input, one epoch, one head) is trained for the rows that need a good model beside a bad
input, and for the images that are answered rather than refused (grayscale, odd sizes).
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from bad_input_rows import ROWS
from bad_input_workspace import build_workspace, snapshot
from PIL import Image
from typer.testing import CliRunner

from whydrive.cli import app
from whydrive.paths import AGENT_DIR

runner = CliRunner()
WHYDRIVE = Path(sys.executable).with_name("whydrive")


@pytest.fixture(scope="module")
def ws(tmp_path_factory) -> Path:
    return build_workspace(tmp_path_factory.mktemp("bad-inputs"))


@pytest.fixture(scope="module")
def ports():
    """(a port another server is listening on, a port free a moment ago)."""
    with socket.socket() as free:
        free.bind(("127.0.0.1", 0))
        free_port = free.getsockname()[1]
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        yield s.getsockname()[1], free_port


def _assert_one_error_line(stderr: str, names: str | tuple[str, ...], fill: dict) -> None:
    lines = stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), stderr
    for name in (names,) if isinstance(names, str) else names:
        assert name.format(**fill) in lines[0], lines[0]


@pytest.mark.parametrize(("args", "names"), [r[1:] for r in ROWS], ids=[r[0] for r in ROWS])
def test_bad_input_is_one_line_and_changes_nothing(args, names, ws, ports, monkeypatch):
    import whydrive.paths

    # The committed explainer may or may not be there: the rows that use the default
    # model see it absent.
    monkeypatch.setattr(whydrive.paths, "VQA_DIR", ws / "cwd" / "models" / "vqa-town01")
    monkeypatch.chdir(ws / "cwd")
    fill = {"ws": ws, "port": ports[0], "free": ports[1]}
    before = snapshot(ws)
    result = runner.invoke(app, [a.format(**fill) for a in args])
    assert isinstance(result.exception, SystemExit), result.exception
    assert result.exit_code == 2, result.output
    _assert_one_error_line(result.stderr, names, fill)
    assert "Traceback" not in result.output
    assert result.stdout == ""
    assert snapshot(ws) == before


def test_the_table_covers_every_command():
    groups = {"town show", "town stats", "town export", "town view", "driver eval",
              "agent train", "drive", "dataset build", "dataset import-vqa-ad", "vqa train",
              "vqa evaluate", "vqa crossval", "vqa faithfulness", "vqa refusal", "vqa ask", "serve",
              "log show", "log verify", "log export", "bench sim", "bench render", "bench vqa",
              "demo"}
    seen = {" ".join(a[:1]) if a[0] in ("drive", "serve", "demo") else " ".join(a[:2])
            for _, a, _ in ROWS}
    assert groups <= seen, groups - seen
    assert len(ROWS) >= 40


def test_train_init_goes_on_from_the_checkpoint(ws, tmp_path):
    """`vqa train --init`: the start's model config and weights, the start scored first."""
    from whydrive.vqa.checkpoint import load_checkpoint

    start = ws / "good" / "model"
    result = runner.invoke(app, ["vqa", "train", "--data", str(ws / "good" / "ds"), "--init",
                                 str(start), "--epochs", "1", "--out", str(tmp_path / "m")])
    assert result.exit_code == 0, result.output
    _, ckpt = load_checkpoint(tmp_path / "m")
    _, first = load_checkpoint(start)
    assert ckpt["model_config"] == first["model_config"]
    assert ckpt["train_config"]["init"] == str(start)
    kept = json.loads(result.stdout.splitlines()[-1])["best_epoch"]  # a list for >1 heads
    assert ckpt["members"] == first["members"] == 1 and kept in (-1, 0)
    # The start's own validation scores are kept, to compare its epochs against.
    start_scores = ckpt["start_scores"]
    assert 0 <= start_scores["val_accuracy"] <= 1 and start_scores["val_loss"] > 0
    if kept == 0:
        assert ckpt["history"][0]["val_accuracy"] >= start_scores["val_accuracy"] - 1e-5 or \
            ckpt["train_config"]["select"] == "loss"
    assert "start_scores" in json.loads((tmp_path / "m" / "config.json").read_text())
    printed = json.loads(result.stdout.splitlines()[-1])
    assert printed["start_val_accuracy"] == start_scores["val_accuracy"]


# ---- a real terminal ----------------------------------------------------------------------

REAL_ROWS = ("town-corrupt-json", "ask-image-not-image", "ask-model-missing",
             "drive-model-missing")
"""The bugs found first (a traceback for a non-image and for a missing model, a drive
failing inside its worker), and a town, run by the executable."""


def test_no_traceback_reaches_a_terminal(ws):
    """The executable, as a user runs it: the rows at once, each its own process."""
    rows = {r[0]: r[1:] for r in ROWS}
    env = {**os.environ, "COLUMNS": "80", "OMP_NUM_THREADS": "1"}
    fill = {"ws": ws}
    before = snapshot(ws)
    procs = [subprocess.Popen([str(WHYDRIVE), *[a.format(**fill) for a in rows[r][0]]],
                              cwd=ws / "cwd", env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for r in REAL_ROWS]
    for p, r in zip(procs, REAL_ROWS, strict=True):
        out, err = p.communicate(timeout=120)
        assert p.returncode == 2, err
        assert out == "" and "Traceback" not in err
        _assert_one_error_line(err, rows[r][1], fill)
    assert snapshot(ws) == before


# ---- images that are answered, and the previous frame -------------------------------------


def test_grayscale_odd_size_and_alpha_images_are_answered(ws, tmp_path):
    """A grayscale, palette or alpha image is converted to RGB and any size is resized by
    the encoder: these are answered, not refused."""
    bad = ws / "bad"
    Image.fromarray(np.random.default_rng(1).integers(0, 255, (64, 96), dtype=np.uint8),
                    "L").save(tmp_path / "gray.png")
    Image.new("RGBA", (97, 61), (10, 200, 30, 128)).save(tmp_path / "alpha.png")
    Image.new("RGB", (333, 17), (200, 10, 30)).save(tmp_path / "odd.jpg")
    Image.new("P", (96, 64)).save(tmp_path / "palette.png")
    lines = [{"image": str(tmp_path / n), "question": "Why is the car doing this?"}
             for n in ("gray.png", "alpha.png", "odd.jpg", "palette.png")]
    lines.append({**lines[0], "prev_image": str(tmp_path / "gray.png")})
    batch = tmp_path / "batch.jsonl"
    batch.write_text("\n".join(json.dumps(x) for x in lines) + "\n")
    res = runner.invoke(app, ["vqa", "ask", "--model", str(ws / "good" / "model"), "--batch",
                              str(batch)])
    assert res.exit_code == 0, res.output
    answers = [json.loads(x) for x in res.stdout.splitlines()]
    assert len(answers) == 5 and all(len(a["top5"]) == 5 for a in answers)
    assert res.stderr.startswith("note: 4 of 5 line(s)") and "single frame" in res.stderr
    res = runner.invoke(app, ["vqa", "ask", "--model", str(ws / "good" / "model"), "--image",
                              str(bad / "ok.jpg"), "--question", "Why?"])
    assert res.exit_code == 0 and len(res.stdout.splitlines()) == 5
    assert res.stderr == "note: no --prev-image: answered from a single frame, so motion is " \
                         "not seen\n"


# ---- drive workers ------------------------------------------------------------------------


def test_a_failed_worker_reports_its_cause_and_leaves_no_directory(tmp_path):
    """Past the up-front checks (`check=False`), a worker's failure comes back as its one-
    line cause, and the drive directory this call made is gone again."""
    from whydrive.drivelog.record import DriveConfig, DriveFailed, record_drives

    cfg = DriveConfig(town="town02", driver="agent", model=str(tmp_path / "absent"), routes=1)
    out = tmp_path / "new" / "drive"
    with pytest.raises(DriveFailed, match=r"drive worker failed: ValueError: .*absent: no such "
                                          r"directory.*no episode was finished"):
        record_drives(cfg, out, progress=False, check=False)
    assert not (tmp_path / "new").exists()


def test_the_default_agent_string_is_recorded_and_found_from_anywhere(tmp_path, monkeypatch):
    from whydrive.drivelog.drive_config import DEFAULT_AGENT, DriveConfig, agent_path, drive_info

    monkeypatch.chdir(tmp_path)
    assert agent_path(DEFAULT_AGENT) == AGENT_DIR
    assert agent_path("elsewhere/agent") == Path("elsewhere/agent")
    assert drive_info(DriveConfig(model=DEFAULT_AGENT))["model"] == "models/agent-town01"
