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
from whydrive.drivelog.frames import FrameReader
from whydrive.drivelog.record import DriveConfig, record_drives


def test_writer_api_round_trip(tmp_path):
    w = DriveLogWriter.create(tmp_path, {"town": "town02", "seed": 1, "driver": "expert",
                                         "fps": 30})
    w.start_episode(0)
    frames = [np.full((48, 64, 3), 10 * k, dtype=np.uint8) for k in range(12)]
    for k, frame in enumerate(frames):
        w.add_frame(frame, {"t_s": k / 30, "maneuver": "go_straight", "in_lane": True})
    w.save_episode({"outcome": "goal"})
    w.finalize()
    log = DriveLog(tmp_path)
    assert [r["episode"] for r in log.episodes] == [0]
    df = log.table(0)
    assert len(df) == 12 and list(df["frame"]) == list(range(12))
    # Video only (the default): no JPEG files, each row names its frame of the video.
    assert not (tmp_path / "frames").exists() and log.episodes[0]["frames_dir"] is None
    assert df["image"][5] == "videos/episode_000000.mp4#000005"
    reader = imageio_ffmpeg.read_frames(str(tmp_path / log.episodes[0]["video"]))
    meta = next(reader)
    assert meta["fps"] == 30 and tuple(meta["size"]) == (64, 48)
    assert sum(1 for _ in reader) == 12
    with FrameReader() as fr:
        back = [fr.read(log.frame_ref(r)) for r in df["image"]]
    assert all(b.shape == (48, 64, 3) for b in back)
    # H.264 at crf 20 keeps flat grey levels within a few levels.
    assert max(np.abs(b.astype(int) - f).max() for b, f in zip(back, frames, strict=True)) <= 4


def test_jpeg_frames_are_files_and_both_keeps_the_video_too(tmp_path):
    for store in ("jpeg", "both"):
        root = tmp_path / store
        w = DriveLogWriter.create(root, {"town": "town02", "seed": 1, "fps": 10}, frames=store)
        w.start_episode(0)
        for k in range(4):
            w.add_frame(np.full((48, 64, 3), 40 * k, dtype=np.uint8), {"t_s": k / 10})
        w.save_episode({"outcome": "goal"})
        log = DriveLog(root)
        rel = log.table(0)["image"][2]
        assert rel == "frames/episode_000000/000002.jpg"
        assert Image.open(root / rel).size == (64, 48)
        assert (root / "videos" / "episode_000000.mp4").exists() == (store == "both")


def test_video_frames_read_in_any_order_are_the_frames_decoded_in_order(tmp_path):
    """A jump (backwards, or far ahead) restarts the decoder with a seek: the pixels must be
    those of decoding from the start. Frames vary, so a frame off by one would show."""
    w = DriveLogWriter.create(tmp_path, {"town": "town02", "seed": 1, "fps": 10})
    w.start_episode(0)
    rng = np.random.default_rng(0)
    for k in range(300):
        w.add_frame(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8), {"t_s": k / 10})
    w.save_episode({"outcome": "goal"})
    log = DriveLog(tmp_path)
    refs = [log.frame_ref(r) for r in log.table(0)["image"]]
    with FrameReader() as fr:
        in_order = [np.array(fr.read(r)) for r in refs]
    order = [299, 3, 250, 251, 100, 97, 0, 180, 140]
    with FrameReader(keep=4) as fr:
        for k in order:
            assert np.array_equal(fr.read(refs[k]), in_order[k]), k
        many = fr.read_many([refs[k] for k in order])
        assert all(np.array_equal(a, in_order[k]) for a, k in zip(many, order, strict=True))
    with pytest.raises(ValueError, match="ends before frame 400"):
        FrameReader().read(refs[0].replace("#000000", "#000400"))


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


def test_wide_looks_are_drawn_per_episode_with_their_camera_mount(tmp_path):
    from whydrive.sensors import Appearance

    cfg = DriveConfig(town="town02", driver="expert", routes=2, seed=4, width=96, height=72,
                      appearance="wide", route_max_m=300, fps=10)
    record_drives(cfg, tmp_path, progress=False)
    log = DriveLog(tmp_path)
    looks = [ep["appearance"] for ep in log.episodes]
    for k, look in enumerate(looks):
        want = Appearance.wide(cfg.episode_seed(k))
        assert look["name"] == want.name and look["camera_pitch_deg"] == want.camera_pitch_deg
        assert look["camera_height_m"] == want.camera_height_m
    assert looks[0] != looks[1]


def test_a_look_rendered_larger_is_stored_at_the_drives_size_with_its_boxes(tmp_path):
    from whydrive.sensors import Appearance

    # The first seeds whose wide look renders at 1038x780 with motion blur.
    seed = next(s for s in range(100) if Appearance.wide(s * 1_000_003).render_size
                and Appearance.wide(s * 1_000_003).motion_blur > 0)
    cfg = DriveConfig(town="town02", driver="expert", routes=1, seed=seed, width=160,
                      height=120, appearance="wide", route_max_m=250, fps=10, traffic="busy",
                      frames="jpeg")
    record_drives(cfg, tmp_path, progress=False)
    log = DriveLog(tmp_path)
    assert log.episodes[0]["appearance"]["render_size"] == [1038, 780]
    from PIL import Image

    first = log.table(0)["image"].iloc[0]
    assert np.asarray(Image.open(log.frame_ref(first))).shape == (120, 160, 3)
    actors = log.actors(0)
    assert len(actors) > 0
    assert actors["x1"].max() <= 160 + 1e-6 and actors["y1"].max() <= 120 + 1e-6
    assert (actors["visible_px"] <= actors["box_px"]).all()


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


def test_a_traffic_drive_draws_far_side_heads_unless_told_not_to(tmp_path):
    # A drive in traffic gives every light a far-side head (so its red-light frames show
    # their cause) unless --no-far-signals says otherwise.
    out = tmp_path / "drive"
    args = [sys.executable, "-m", "whydrive.cli", "drive", "--town", "town02", "--driver",
            "expert", "--routes", "1", "--seed", "3", "--width", "96", "--height", "72",
            "--fps", "10", "--route-max-m", "250", "--traffic", "light", "--no-video",
            "--out", str(out)]
    res = subprocess.run(args, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    assert DriveLog(out).info["config"]["far_signals"] is True
    # The same directory under --no-far-signals is another drive: refused, nothing lost.
    res = subprocess.run([*args, "--no-far-signals"], capture_output=True, text=True,
                         timeout=600)
    assert res.returncode != 0 and "holds a different drive" in res.stderr
    assert DriveLog(out).info["config"]["far_signals"] is True
    assert len(DriveLog(out).episodes) == 1


def test_walker_counts_change_the_drives_traffic_and_old_drives_still_match(tmp_path):
    from whydrive.drivelog.drive_config import check_drive_config, drive_info, env_config_of
    from whydrive.world.town import Town
    from whydrive.world.traffic import Traffic

    preset = DriveConfig(town="town01", driver="expert", traffic="busy", far_signals=True)
    # Left at the preset's, the counts are not in the info: a drive recorded before they
    # existed has the same info and resumes.
    assert "jaywalkers" not in drive_info(preset)["config"]
    assert "pedestrians" not in drive_info(preset)["config"]
    cfg = DriveConfig(town="town01", driver="expert", traffic="busy", far_signals=True,
                      jaywalkers=12)
    assert drive_info(cfg)["config"]["jaywalkers"] == 12
    traffic = env_config_of(cfg).traffic
    assert traffic.jaywalkers == 12 and traffic.far_signals and traffic.cars == 24
    with Traffic.create(Town.named("town01"), traffic, seed=5) as tr:
        assert len(tr._jay) == 12
    with pytest.raises(ValueError, match="jaywalkers is -2, expected an integer of 0 or more"):
        check_drive_config(DriveConfig(driver="expert", traffic="busy", jaywalkers=-2))
    with pytest.raises(ValueError, match="jaywalkers is set with traffic none"):
        check_drive_config(DriveConfig(driver="expert", jaywalkers=2))


def test_drive_refuses_walker_counts_without_traffic(tmp_path):
    res = subprocess.run([sys.executable, "-m", "whydrive.cli", "drive", "--driver", "expert",
                          "--routes", "1", "--jaywalkers", "5", "--out", str(tmp_path / "d")],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode != 0 and "--jaywalkers with --traffic none" in res.stderr
    assert not (tmp_path / "d").exists()
