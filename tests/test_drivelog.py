import json
import os
import signal
import subprocess
import sys
import time

import imageio_ffmpeg
import numpy as np
import pandas as pd
import pytest
from PIL import Image

from whydrive.drivelog import DriveLog, DriveLogWriter
from whydrive.drivelog.record import DriveConfig, record_drives


def test_writer_api_round_trip(tmp_path):
    w = DriveLogWriter.create(tmp_path, {"town": "town02", "seed": 1, "driver": "expert",
                                         "fps": 30})
    w.start_episode(0)
    for k in range(12):
        frame = np.full((48, 64, 3), 10 * k, dtype=np.uint8)
        w.add_frame(frame, {"t_s": k / 30, "maneuver": "go_straight", "in_lane": True})
    w.save_episode({"outcome": "goal"})
    w.finalize()
    log = DriveLog(tmp_path)
    assert [r["episode"] for r in log.episodes] == [0]
    df = log.table(0)
    assert len(df) == 12 and list(df["frame"]) == list(range(12))
    assert Image.open(tmp_path / df["image"][5]).size == (64, 48)
    reader = imageio_ffmpeg.read_frames(str(tmp_path / log.episodes[0]["video"]))
    meta = next(reader)
    assert meta["fps"] == 30 and tuple(meta["size"]) == (64, 48)
    assert sum(1 for _ in reader) == 12


def test_a_different_drive_is_refused_in_the_same_directory(tmp_path):
    DriveLogWriter.create(tmp_path, {"town": "town02", "seed": 1})
    with pytest.raises(ValueError, match="field 'seed' differs"):
        DriveLogWriter.create(tmp_path, {"town": "town02", "seed": 2})


def test_unknown_drive_log_version(tmp_path):
    (tmp_path / "meta").mkdir()
    (tmp_path / "meta" / "info.json").write_text(json.dumps({"format": "whydrive.drivelog",
                                                            "version": 9}))
    with pytest.raises(ValueError, match="unknown version 9"):
        DriveLog(tmp_path)


def test_recorded_rows_carry_the_ground_truth(tmp_path):
    cfg = DriveConfig(town="town02", driver="expert", routes=1, seed=3, width=96, height=72,
                      appearance="noon", route_max_m=300)
    res = record_drives(cfg, tmp_path, progress=False)
    log = DriveLog(tmp_path)
    df = log.table(0)
    assert res["frames"] == len(df) == log.episodes[0]["frames"]
    # 30 frames/s: one frame per physics tick, times 1/30 s apart.
    assert np.allclose(np.diff(df["t_s"]), 1 / 30)
    for col in ("x", "y", "yaw", "speed_mps", "steering", "throttle", "reward", "maneuver",
                "junction_branch", "prop_left_m", "in_lane"):
        assert col in df.columns
    assert log.info["format"] == "whydrive.drivelog" and log.info["seed"] == 3
    assert log.episodes[0]["outcome"] == "goal"


def test_killed_drive_keeps_finished_episodes_and_resumes(tmp_path):
    out = tmp_path / "drive"
    args = [sys.executable, "-m", "whydrive.cli", "drive", "--town", "town02", "--driver",
            "expert", "--routes", "3", "--seed", "5", "--width", "96", "--height", "72",
            "--appearance", "noon", "--no-video", "--out", str(out)]
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    deadline = time.time() + 240
    while time.time() < deadline and not (out / "meta/episodes/episode_000000.json").exists():
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    log = DriveLog(out)
    done = [r["episode"] for r in log.episodes]
    assert 0 in done and len(done) < 3
    for r in log.episodes:  # every finished episode is whole
        assert len(pd.read_parquet(out / r["data"])) == r["frames"]
    res = subprocess.run(args, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    summary = json.loads(res.stdout.strip().splitlines()[-1])
    assert summary["episodes"] == 3 and summary["recorded_now"] == 3 - len(done)
