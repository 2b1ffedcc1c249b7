"""Recording on a real local Ray cluster: a head and a second node, two raylets on this
machine, each with one CPU (`ray.cluster_utils.Cluster` starts and stops its own)."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from whydrive.drivelog import DriveLog
from whydrive.drivelog.record import DriveConfig, DriveFailed, record_drives

ray = pytest.importorskip("ray")

CFG = dict(town="town02", driver="expert", seed=4, width=96, height=72, fps=10,
           route_max_m=300.0)


@pytest.fixture(scope="module")
def cluster():
    from ray.cluster_utils import Cluster

    c = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
    c.add_node(num_cpus=1)
    c.wait_for_nodes()
    yield c
    c.shutdown()


@pytest.fixture(scope="module")
def local_drive(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("local") / "drive"
    record_drives(DriveConfig(routes=3, **CFG), out, workers=2, progress=False)
    return out


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file()}


def _decoded(path: Path) -> np.ndarray:
    """Every frame of an episode's video, decoded (frames x height x width x 3)."""
    import imageio_ffmpeg

    frames = imageio_ffmpeg.read_frames(str(path))
    w, h = next(frames)["size"]
    return np.stack([np.frombuffer(f, np.uint8).reshape(h, w, 3) for f in frames])


def _assert_same_drive(local: Path, other: Path) -> None:
    """The same files; tables and actors byte for byte (same renderer build here: the
    actors' rows hold the ID pass's pixel counts, so the camera saw the same in both);
    videos byte for byte, or else the same frames to within what H.264 changes.

    Nearly always the videos are identical. In four CI runs out of many, all on a loaded
    machine, one episode's video was not: the one kept (`test_a_killed_drive...`, episode 2)
    differed in one frame of 390, in 9 pixels at the frame's right edge by at most 2 levels,
    every table identical. x264 is deterministic at any thread count, so the renderer is
    the likelier source; recording the same drive three times in a row here gave the same
    bytes each time, and the cause is not found."""
    a, b = _files(local), _files(other)
    assert sorted(a) == sorted(b)
    differ = [k for k in a if a[k] != b[k]]
    assert [k for k in differ if not k.endswith(".mp4")] == []
    for k in differ:
        fa, fb = _decoded(local / k), _decoded(other / k)
        assert fa.shape == fb.shape, k
        diff = np.abs(fa.astype(np.int16) - fb.astype(np.int16)).mean(axis=(1, 2, 3))
        assert diff.max() <= 1.5, (k, diff.round(2).tolist())


def test_a_drive_on_ray_is_the_drive_recorded_locally(cluster, local_drive, tmp_path):
    local, on_ray = local_drive, tmp_path / "ray"
    # Through the command line, as a user runs it: a separate process joins the cluster.
    res = subprocess.run([str(Path(sys.executable).parent / "whydrive"), "drive",
                          "--town", "town02", "--driver", "expert", "--routes", "2",
                          "--seed", "4", "--width", "96", "--height", "72", "--fps", "10",
                          "--route-max-m", "300", "--out", str(on_ray),
                          "--ray", cluster.address], capture_output=True, text=True,
                         timeout=300)
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout.strip().splitlines()[-1])["recorded_now"] == 2
    # Rerun with one route more: only the new episode is recorded (resume).
    again = record_drives(DriveConfig(routes=3, **CFG), on_ray, progress=False,
                          ray=cluster.address)
    assert again["recorded_now"] == 1 and again["episodes"] == 3
    _assert_same_drive(local, on_ray)
    assert len(DriveLog(on_ray).frames()) == sum(r["frames"] for r in DriveLog(local).episodes)


def test_a_failing_task_reports_its_one_line_cause_and_keeps_nothing(cluster, tmp_path):
    out = tmp_path / "new" / "drive"
    cfg = DriveConfig(routes=2, **{**CFG, "driver": "agent"}, model=str(tmp_path / "nope"))
    with pytest.raises(DriveFailed) as e:
        record_drives(cfg, out, progress=False, check=False, ray=cluster.address)
    msg = str(e.value)
    assert "\n" not in msg and "drive task failed: episode" in msg
    assert "no episode was finished" in msg
    assert not (tmp_path / "new").exists()


def test_an_address_where_no_cluster_runs_is_one_clear_line(tmp_path):
    res = subprocess.run([str(Path(sys.executable).parent / "whydrive"), "drive",
                          "--driver", "expert", "--routes", "1", "--out", str(tmp_path / "d"),
                          "--ray", "127.0.0.1:1"], capture_output=True, text=True, timeout=120)
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "--ray 127.0.0.1:1" in lines[0], res.stderr
    assert not (tmp_path / "d").exists()


def test_a_killed_drive_on_ray_keeps_its_finished_episodes_and_resumes(cluster, local_drive,
                                                                       tmp_path):
    import signal
    import time

    out = tmp_path / "ray"
    proc = subprocess.Popen([str(Path(sys.executable).parent / "whydrive"), "drive",
                             "--town", "town02", "--driver", "expert", "--routes", "3",
                             "--seed", "4", "--width", "96", "--height", "72", "--fps", "10",
                             "--route-max-m", "300", "--out", str(out), "--ray",
                             cluster.address], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    episodes = out / "meta" / "episodes"
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and not (episodes.is_dir() and any(episodes.iterdir())):
        time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    # Ray ends a dead driver's tasks when it notices the driver is gone.
    time.sleep(3)
    done = len(list(episodes.glob("*.json")))
    assert 1 <= done < 3  # killed with work left, so the rerun has something to resume
    res = record_drives(DriveConfig(routes=3, **CFG), out, progress=False,
                        ray=cluster.address)
    assert res["recorded_now"] == 3 - done and res["episodes"] == 3
    _assert_same_drive(local_drive, out)
