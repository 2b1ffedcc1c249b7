"""Every bad input to every command gets one line on stderr, `error: <sentence naming the file
or flag>`, exit status 2, no traceback, and leaves every file as it was (no new output
directory either).

The table below runs in-process (typer's CliRunner); a few rows run the real `whydrive`
executable to show that no traceback reaches a terminal. One tiny strong checkpoint (64x96
input, one epoch, one head) is trained for the rows that need a good model beside a bad
input, and for the images that are answered rather than refused (grayscale, odd sizes).
"""

from __future__ import annotations

import csv
import hashlib
import json
import os
import socket
import sqlite3
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from typer.testing import CliRunner

from whydrive.cli import app
from whydrive.paths import AGENT_DIR
from whydrive.world.town import Town

runner = CliRunner()
WHYDRIVE = Path(sys.executable).with_name("whydrive")

CATEGORIES = {"Go_straight": "Why is the car going straight?",
              "Turn_left": "Why is the car turning to the left?",
              "Turn_right": "Why is the car turning to the right?",
              "Turn_left_at_junction": "Why is the car turning left at T-junction?",
              "Turn_right_at_junction": "Why is the car turning right at T-junction?"}


# ---- the workspace: good artefacts beside bad ones ----------------------------------------


def _jpeg(path: Path, rgb: tuple[int, int, int], size=(96, 64), seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    a = np.clip(np.array(rgb) + rng.integers(-20, 20, (size[1], size[0], 3)), 0, 255)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(a.astype(np.uint8)).save(path, quality=90)


def _dataset(ws: Path) -> Path:
    """A 20-frame dataset (2 segments x 2 frames per category), imported as VQA-AD."""
    from whydrive.dataset.vqa_ad import import_vqa_ad

    frames = ws / "src" / "frames"
    rows = []
    for c, (name, question) in enumerate(CATEGORIES.items()):
        for seg in (1, 2):
            for f in (1, 2):
                img = f"{name}_seg{seg}_frame{f}.jpg"
                _jpeg(frames / img, (40 * c + 30, 200 - 30 * c, 90), seed=10 * c + 2 * seg + f)
                rows.append({"Question_ID": len(rows) + 1, "Question": question,
                             "Type": "Causal", "Answer": "x", "Path": f"C:\\data\\{img}"})
    sheet = ws / "src" / "vqa.csv"
    with sheet.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    import_vqa_ad(sheet, frames, ws / "good" / "ds", protocol="neutral", split="train")
    return ws / "good" / "ds"


def _drive(root: Path, episodes: int = 1) -> Path:
    from whydrive.drivelog import DriveLogWriter

    w = DriveLogWriter.create(root, {"town": "town02", "seed": 0, "driver": "expert",
                                     "model": None, "fps": 30, "config": {"fps": 30}},
                              frames="jpeg")
    for k in range(episodes):
        w.start_episode(k)
        for i in range(6):
            w.add_frame(np.full((64, 96, 3), 20 * i, dtype=np.uint8),
                        {"t_s": i / 30, "maneuver": "go_straight", "progress_m": i * 0.3})
        w.save_episode({"outcome": "goal"})
    w.finalize()
    return root


@pytest.fixture(scope="module")
def ws(tmp_path_factory) -> Path:
    from whydrive.serve.forensic import ForensicLog
    from whydrive.vqa.recipes import TrainConfig, config_for
    from whydrive.vqa.train import train_vqa

    ws = tmp_path_factory.mktemp("bad-inputs")
    (ws / "cwd").mkdir()  # the working directory of every row: stray writes are caught
    good, bad = ws / "good", ws / "bad"
    bad.mkdir()
    ds = _dataset(ws)
    threads = torch.get_num_threads()
    ckpt = train_vqa(ds, good / "model", config_for("strong", input_hw=(64, 96), crop_top=0.0),
                     TrainConfig(epochs=1, members=1, min_steps_per_epoch=1), progress=False)
    torch.set_num_threads(threads)
    _drive(good / "drive")
    _drive(good / "drive-unfinished", episodes=0)
    log = ForensicLog(good / "log.db")
    for i in range(3):
        log.append({"t_s": float(i), "kind": "question", "question": "why?"})
    log.close()

    # Images.
    _jpeg(bad / "ok.jpg", (90, 90, 90))
    (bad / "text.jpg").write_text("this is not an image\n")
    data = (bad / "ok.jpg").read_bytes()
    (bad / "truncated.jpg").write_bytes(data[: len(data) // 2])
    (bad / "empty.png").write_bytes(b"")
    Image.new("RGB", (64, 48)).save(bad / "small.png")
    # Checkpoints.
    for name, content in (("text", b"not a checkpoint\n"), ("empty", b"")):
        (bad / f"ck-{name}").mkdir()
        (bad / f"ck-{name}" / "model.pt").write_bytes(content)
    (bad / "ck-zip").mkdir()
    with zipfile.ZipFile(bad / "ck-zip" / "model.pt", "w") as z:
        z.writestr("readme.txt", "a zip, not a checkpoint")
    (bad / "ck-dict").mkdir()
    torch.save({"weights": torch.zeros(3)}, bad / "ck-dict" / "model.pt")
    (bad / "ck-v1").mkdir()
    torch.save({**ckpt, "version": 1}, bad / "ck-v1" / "model.pt")
    (bad / "ck-no-vocab").mkdir()
    torch.save({k: v for k, v in ckpt.items() if k != "vocab"}, bad / "ck-no-vocab" / "model.pt")
    raw = (good / "model" / "model.pt").read_bytes()
    (bad / "ck-truncated").mkdir()
    (bad / "ck-truncated" / "model.pt").write_bytes(raw[: len(raw) // 2])
    # Agents.
    meta = json.loads((AGENT_DIR / "agent.json").read_text())
    (bad / "ag-zip").mkdir()
    (bad / "ag-zip" / "agent.json").write_text(json.dumps(meta))
    (bad / "ag-zip" / "model.zip").write_text("not a zip")
    (bad / "ag-version").mkdir()
    (bad / "ag-version" / "agent.json").write_text(json.dumps({**meta, "format_version": 99}))
    (bad / "ag-json").mkdir()
    (bad / "ag-json" / "agent.json").write_text("{")
    # Towns.
    (bad / "town-corrupt.json").write_text('{"format": "whydrive.town", ')
    (bad / "town-empty.json").write_text("")
    (bad / "town-binary.json").write_bytes(bytes(range(256)))
    head = {"format": "whydrive.town", "version": 1, "name": "t", "seed": 0,
            "lane_width": 3.5, "sidewalk_width": 2.0, "speed_limit": 10.0}
    (bad / "town-v7.json").write_text(json.dumps({**head, "version": 7}))
    (bad / "town-roads-int.json").write_text(json.dumps(
        {**head, "roads": 5, "junctions": [], "lanes": [], "props": []}))
    (bad / "town-no-lanes.json").write_text(json.dumps(
        {**head, "roads": [], "junctions": [], "lanes": [], "props": []}))
    town = json.loads(json.dumps(Town.named("town02").to_dict()))
    town["lanes"][0]["piece"]["start"] = ["a", 0]
    (bad / "town-point.json").write_text(json.dumps(town))
    # Drives and datasets that are not.
    (bad / "junk").mkdir()
    (bad / "junk" / "notes.txt").write_text("some other folder")
    (bad / "empty-dir").mkdir()
    (bad / "drive-info").mkdir()
    (bad / "drive-info" / "meta").mkdir()
    (bad / "drive-info" / "meta" / "info.json").write_text("{not json")
    empty_ds = bad / "ds-empty"
    for f in ("answers.json", "meta/info.json"):
        (empty_ds / f).parent.mkdir(parents=True, exist_ok=True)
        (empty_ds / f).write_bytes((ds / f).read_bytes())
    with (ds / "train.csv").open() as fh:
        (empty_ds / "train.csv").write_text(fh.readline())
    # Logs, CSVs, batches, a plain file.
    (bad / "random.db").write_bytes(np.random.default_rng(0).bytes(4096))
    conn = sqlite3.connect(bad / "other.db")
    conn.execute("CREATE TABLE users (name TEXT)")
    conn.commit()
    conn.close()
    (bad / "afile").write_text("a plain file\n")
    (bad / "binary.csv").write_bytes(b"\xff\xfe\x00garbage" * 10)
    (bad / "no-path.csv").write_text("Question_ID,Question,Answer\n1,Why?,Because.\n")
    (bad / "nomatch.csv").write_text("Question,Answer,Path\nWhy is the car going straight?,"
                                     "Because the road is clear.,C:\\x\\absent.jpg\n")
    (bad / "frames").mkdir()
    (bad / "frames" / "Go_straight_seg1_frame1.jpg").write_text("broken")
    (bad / "broken-image.csv").write_text("Question,Answer,Path\nWhy is the car going straight?,"
                                          "Because the road is clear.,"
                                          "Go_straight_seg1_frame1.jpg\n")
    (bad / "batch-json.jsonl").write_text('{"image": "x.jpg", "question": "why?"}\n{oops\n')
    (bad / "batch-noq.jsonl").write_text(json.dumps({"image": str(bad / "ok.jpg")}) + "\n")
    (bad / "batch-prev.jsonl").write_text(json.dumps(
        {"image": str(bad / "ok.jpg"), "question": "why?",
         "prev_image": str(bad / "truncated.jpg")}) + "\n")
    return ws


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


def _snapshot(root: Path) -> dict[str, str]:
    """Every file's hash and every directory, under `root`."""
    out = {}
    for p in sorted(root.rglob("*")):
        rel = str(p.relative_to(root))
        out[rel] = hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir"
    return out


# ---- the table ----------------------------------------------------------------------------

G, B = "{ws}/good", "{ws}/bad"
MODEL, DS, DRIVE, LOG = f"{G}/model", f"{G}/ds", f"{G}/drive", f"{G}/log.db"
ASK = ["vqa", "ask", "--question", "Why is the car doing this?"]
SERVE = ["serve", "--port", "{free}", "--db", f"{G}/new.db"]

# (id, arguments, texts the error line must contain: the offending file or flag, and what
# is wrong with it where the row could otherwise pass for another reason)
ROWS: list[tuple[str, list[str], str | tuple[str, ...]]] = [
    # town show / stats / export / view
    ("town-corrupt-json", ["town", "stats", f"{B}/town-corrupt.json"],
     ("town-corrupt.json", "not valid JSON")),
    ("town-empty-file", ["town", "stats", f"{B}/town-empty.json"], ("town-empty.json", "JSON")),
    ("town-missing-file", ["town", "stats", f"{B}/absent.json"], ("absent.json", "no such file")),
    ("town-binary", ["town", "stats", f"{B}/town-binary.json"],
     ("town-binary.json", "UTF-8")),
    ("town-version-7", ["town", "stats", f"{B}/town-v7.json"], ("town-v7.json", "version 7")),
    ("town-roads-not-list", ["town", "stats", f"{B}/town-roads-int.json"], "'roads'"),
    ("town-no-lanes", ["town", "show", f"{B}/town-no-lanes.json", "--out", f"{G}/t.png"],
     ("town-no-lanes.json", "no lane")),
    ("town-point-not-number", ["town", "export", f"{B}/town-point.json", "--out",
                               f"{G}/new/t.json"],
     ("town-point.json", "lanes[0].piece", "'start'")),
    ("town-unknown-name", ["town", "stats", "town99"], "town99"),
    ("town-generated-size", ["town", "stats", "generated:1:1x1"], "1x1"),
    ("town-show-out-dir", ["town", "show", "town02", "--out", f"{G}/drive"],
     ("--out", "is a directory")),
    ("town-show-out-format", ["town", "show", "town02", "--out", f"{G}/t.xyz"],
     ("--out", "t.xyz", ".png")),
    ("town-show-seed-negative", ["town", "show", "town02", "--route", "--seed", "-1", "--out",
                                 f"{G}/t.png"], "--seed"),
    ("town-export-under-file", ["town", "export", "town02", "--out", f"{B}/afile/t.json"],
     "afile"),
    ("town-view-width-0", ["town", "view", "town02", "--out", f"{G}/v.png", "--width", "0"],
     "--width"),
    ("town-view-at-beyond", ["town", "view", "town02", "--out", f"{G}/v.png", "--at", "1e6"],
     "--at"),
    ("town-view-appearance", ["town", "view", "town02", "--out", f"{G}/v.png", "--appearance",
                              "disco"], "--appearance"),
    ("town-view-traffic", ["town", "view", "town02", "--out", f"{G}/v.png", "--traffic",
                           "jam"], "--traffic"),
    # driver eval
    ("driver-traffic", ["driver", "eval", "--traffic", "rush"], "--traffic"),
    ("driver-unknown", ["driver", "eval", "--driver", "robot"], "--driver"),
    ("driver-routes-negative", ["driver", "eval", "--routes", "-1"], "--routes"),
    ("driver-model-missing", ["driver", "eval", "--driver", "agent", "--model", f"{B}/absent"],
     ("absent", "no such directory")),
    ("driver-model-bad-zip", ["driver", "eval", "--driver", "agent", "--model", f"{B}/ag-zip"],
     ("model.zip", "not a readable agent model")),
    ("driver-model-version", ["driver", "eval", "--driver", "agent", "--model",
                              f"{B}/ag-version"], "format_version"),
    ("driver-routes-not-int", ["driver", "eval", "--routes", "many"], "--routes"),
    # agent train
    ("agent-episodes-0", ["agent", "train", "--episodes", "0", "--out", f"{G}/run"],
     "--episodes"),
    ("agent-traffic", ["agent", "train", "--traffic", "rush", "--out", f"{G}/run"],
     "--traffic"),
    ("agent-init-missing", ["agent", "train", "--init", f"{B}/absent", "--out", f"{G}/run"],
     ("absent", "no such directory")),
    ("agent-demo-negative", ["agent", "train", "--demo-steps", "-5", "--out", f"{G}/run"],
     "--demo-steps"),
    ("agent-bc-without-demos", ["agent", "train", "--bc-steps", "100", "--out", f"{G}/run"],
     "demo_steps"),
    ("agent-bc-alpha-without-demos", ["agent", "train", "--bc-alpha", "2.5", "--out",
                                      f"{G}/run"], "demo_steps"),
    ("agent-out-is-file", ["agent", "train", "--out", f"{B}/afile"], "afile"),
    ("agent-out-holds-run", ["agent", "train", "--out", str(AGENT_DIR)],
     ("--out", "already holds")),
    ("agent-resume-nothing", ["agent", "train", "--resume", "--out", f"{G}/run"], "--resume"),
    ("agent-town02", ["agent", "train", "--town", "town02", "--out", f"{G}/run"], "town02"),
    ("agent-out-not-run", ["agent", "train", "--out", f"{B}/junk"],
     ("junk", "no training run")),
    # drive
    ("drive-model-missing", ["drive", "--driver", "agent", "--model", f"{B}/absent", "--out",
                             f"{G}/d"], ("absent", "agent")),
    ("drive-model-bad-json", ["drive", "--model", f"{B}/ag-json", "--out", f"{G}/d"],
     ("agent.json", "not valid JSON")),
    ("drive-routes-negative", ["drive", "--routes", "-3", "--out", f"{G}/d"], "--routes"),
    ("drive-traffic", ["drive", "--traffic", "jam", "--out", f"{G}/d"], "--traffic"),
    ("drive-far-signals-no-traffic", ["drive", "--far-signals", "--out", f"{G}/d"],
     "--far-signals with --traffic none"),
    ("bench-sim-traffic", ["bench", "sim", "--traffic", "jam"], "--traffic"),
    ("bench-render-traffic", ["bench", "render", "--traffic", "jam"], "--traffic"),
    ("drive-fps-7", ["drive", "--fps", "7", "--out", f"{G}/d"], "--fps"),
    ("drive-width-0", ["drive", "--width", "0", "--out", f"{G}/d"], "--width"),
    ("drive-driver-unknown", ["drive", "--driver", "robot", "--out", f"{G}/d"], "--driver"),
    ("drive-appearance", ["drive", "--appearance", "disco", "--out", f"{G}/d"], "--appearance"),
    ("drive-workers-0", ["drive", "--workers", "0", "--out", f"{G}/d"], "--workers"),
    ("drive-frames-unknown", ["drive", "--frames", "gif", "--out", f"{G}/d"], "--frames"),
    ("drive-frames-and-no-video", ["drive", "--frames", "both", "--no-video", "--out",
                                   f"{G}/d"], "--no-video"),
    ("drive-video-odd-width", ["drive", "--width", "641", "--out", f"{G}/d"], "--width 641"),
    ("drive-ray-empty", ["drive", "--ray", "", "--out", f"{G}/d"], "--ray"),
    ("drive-ray-and-workers", ["drive", "--ray", "auto", "--workers", "2", "--out", f"{G}/d"],
     "--workers"),
    ("drive-ray-not-an-address", ["drive", "--driver", "expert", "--ray", "nowhere", "--out",
                                  f"{G}/d"], "--ray nowhere"),
    ("drive-route-max", ["drive", "--route-max-m", "50", "--out", f"{G}/d"], "--route-max-m"),
    ("drive-seed-negative", ["drive", "--seed", "-2", "--out", f"{G}/d"], "--seed"),
    ("drive-town-corrupt", ["drive", "--driver", "expert", "--town", f"{B}/town-corrupt.json",
                            "--out", f"{G}/d"], "town-corrupt.json"),
    ("drive-out-is-file", ["drive", "--driver", "expert", "--out", f"{B}/afile"],
     ("afile", "is a file")),
    ("drive-out-not-drive", ["drive", "--driver", "expert", "--town", "town02", "--out",
                             f"{B}/junk"], ("junk", "no drive log")),
    ("drive-out-other-drive", ["drive", "--driver", "expert", "--town", "town02", "--out",
                               DRIVE], ("drive", "different drive")),
    # dataset build
    ("build-scene-paper-size", ["dataset", "build", "--drives", DRIVE, "--protocol", "scene",
                                "--out", f"{G}/new-ds"], ("--size", "scene protocol")),
    ("build-scene-static-drive", ["dataset", "build", "--drives", DRIVE, "--protocol",
                                  "scene", "--size", "20", "--out", f"{G}/new-ds"],
     "recorded without traffic"),
    ("build-drive-empty-dir", ["dataset", "build", "--drives", f"{B}/empty-dir", "--out",
                               f"{G}/new-ds"], ("empty-dir", "not a drive log")),
    ("build-drive-is-dataset", ["dataset", "build", "--drives", DS, "--out", f"{G}/new-ds"],
     ("ds/meta/info.json", "whydrive.drivelog")),
    ("build-drive-bad-info", ["dataset", "build", "--drives", f"{B}/drive-info", "--out",
                              f"{G}/new-ds"], ("drive-info/meta/info.json", "not valid JSON")),
    ("build-drive-unfinished", ["dataset", "build", "--drives", f"{G}/drive-unfinished",
                                "--out", f"{G}/new-ds"],
     ("drive-unfinished", "no finished episode")),
    ("build-protocol", ["dataset", "build", "--drives", DRIVE, "--protocol", "gossip", "--out",
                        f"{G}/new-ds"], "--protocol"),
    ("build-size-0", ["dataset", "build", "--drives", DRIVE, "--size", "0", "--out",
                      f"{G}/new-ds"], "--size"),
    ("build-boundary-negative", ["dataset", "build", "--drives", DRIVE, "--boundary-extra",
                                 "-1", "--out", f"{G}/new-ds"], "--boundary-extra"),
    ("build-prev-offset-0", ["dataset", "build", "--drives", DRIVE, "--prev-offset", "0",
                             "--out", f"{G}/new-ds"], "--prev-offset"),
    ("build-cf-rounds-0", ["dataset", "build", "--drives", DRIVE, "--protocol", "scene",
                           "--size", "100", "--counterfactual", "10",
                           "--counterfactual-rounds", "0", "--out", f"{G}/new-ds"],
     "--counterfactual-rounds"),
    ("build-majority-slack", ["dataset", "build", "--drives", DRIVE, "--protocol", "scene",
                              "--size", "100", "--train-majority-slack", "0.9", "--out",
                              f"{G}/new-ds"], "--train-majority-slack"),
    ("build-majority-slack-paper", ["dataset", "build", "--drives", DRIVE,
                                    "--train-majority-slack", "0.1", "--out", f"{G}/new-ds"],
     "--train-majority-slack"),
    ("build-out-is-drive", ["dataset", "build", "--drives", DRIVE, "--out", DRIVE],
     ("--out", "no dataset")),
    ("build-out-is-file", ["dataset", "build", "--drives", DRIVE, "--out", f"{B}/afile"],
     "afile"),
    # dataset import-vqa-ad
    ("import-csv-missing", ["dataset", "import-vqa-ad", f"{B}/absent.csv", "--images",
                            f"{B}/frames", "--out", f"{G}/imp"], ("absent.csv", "no such file")),
    ("import-csv-binary", ["dataset", "import-vqa-ad", f"{B}/binary.csv", "--images",
                           f"{B}/frames", "--out", f"{G}/imp"], ("binary.csv", "UTF-8")),
    ("import-csv-no-path", ["dataset", "import-vqa-ad", f"{B}/no-path.csv", "--images",
                            f"{B}/frames", "--out", f"{G}/imp"], "'Path'"),
    ("import-images-not-dir", ["dataset", "import-vqa-ad", f"{B}/nomatch.csv", "--images",
                               f"{B}/afile", "--out", f"{G}/imp"], "--images"),
    ("import-nothing-matches", ["dataset", "import-vqa-ad", f"{B}/nomatch.csv", "--images",
                                f"{B}/frames", "--out", f"{G}/imp"], ("nomatch.csv", "absent.jpg")),
    ("import-broken-image", ["dataset", "import-vqa-ad", f"{B}/broken-image.csv", "--images",
                             f"{B}/frames", "--out", f"{G}/imp"],
     ("broken-image.csv", "Go_straight_seg1_frame1.jpg", "not readable")),
    ("import-protocol", ["dataset", "import-vqa-ad", f"{B}/nomatch.csv", "--images",
                         f"{B}/frames", "--protocol", "gossip", "--out", f"{G}/imp"],
     "--protocol"),
    ("import-split-path", ["dataset", "import-vqa-ad", f"{B}/nomatch.csv", "--images",
                           f"{B}/frames", "--split", "../up", "--out", f"{G}/imp"], "--split"),
    # vqa train
    ("train-data-empty-dir", ["vqa", "train", "--data", f"{B}/empty-dir", "--out",
                              f"{G}/m2"], ("empty-dir", "not a dataset")),
    ("train-data-is-drive", ["vqa", "train", "--data", DRIVE, "--out", f"{G}/m2"],
     ("drive/meta/info.json", "drive log")),
    ("train-data-no-rows", ["vqa", "train", "--data", f"{B}/ds-empty", "--out", f"{G}/m2"],
     ("ds-empty/train.csv", "no rows")),
    ("train-split-missing", ["vqa", "train", "--data", DS, "--split", "nope", "--out",
                             f"{G}/m2"], "'nope'"),
    ("train-epochs-0", ["vqa", "train", "--data", DS, "--epochs", "0", "--out", f"{G}/m2"],
     "--epochs"),
    ("train-members-0", ["vqa", "train", "--data", DS, "--members", "0", "--out", f"{G}/m2"],
     "--members"),
    ("train-crop-top", ["vqa", "train", "--data", DS, "--crop-top", "1.5", "--out", f"{G}/m2"],
     "--crop-top"),
    ("train-input-hw", ["vqa", "train", "--data", DS, "--input-hw", "0x5", "--out", f"{G}/m2"],
     "--input-hw"),
    ("train-model-kind", ["vqa", "train", "--data", DS, "--model", "huge", "--out", f"{G}/m2"],
     "--model"),
    ("train-encoder", ["vqa", "train", "--data", DS, "--image-encoder", "resnet", "--out",
                       f"{G}/m2"], "--image-encoder"),
    ("train-count-cells-paper", ["vqa", "train", "--data", DS, "--model", "paper",
                                 "--count-cells", "--out", f"{G}/m2"], "--count-cells"),
    ("train-object-density-paper", ["vqa", "train", "--data", DS, "--model", "paper",
                                    "--object-density", "--out", f"{G}/m2"],
     "--object-density"),
    ("train-object-density-no-objects", ["vqa", "train", "--data", DS, "--model", "strong",
                                         "--object-density", "--out", f"{G}/m2"],
     ("objects.json", "does not exist")),
    ("train-density-kernel-alone", ["vqa", "train", "--data", DS, "--density-kernel", "3",
                                    "--out", f"{G}/m2"], ("--density-kernel", "--object-density")),
    ("train-augment-style-unknown", ["vqa", "train", "--data", DS, "--augment", "1",
                                     "--augment-style", "wild", "--out", f"{G}/m2"],
     ("--augment-style", "strong")),
    ("train-augment-style-alone", ["vqa", "train", "--data", DS, "--augment-style", "strong",
                                   "--out", f"{G}/m2"], ("--augment-style", "--augment N")),
    ("train-vgg-weights", ["vqa", "train", "--data", DS, "--vgg-weights", f"{B}/absent.pth",
                           "--out", f"{G}/m2"], "--vgg-weights"),
    ("train-lr-negative", ["vqa", "train", "--data", DS, "--lr", "-0.1", "--out", f"{G}/m2"],
     "--lr"),
    ("train-image-swap", ["vqa", "train", "--data", DS, "--image-swap", "2", "--out",
                          f"{G}/m2"], "--image-swap"),
    ("train-out-not-checkpoint", ["vqa", "train", "--data", DS, "--out", f"{B}/junk"],
     ("junk", "no VQA checkpoint")),
    ("train-init-missing", ["vqa", "train", "--data", DS, "--init", f"{B}/absent", "--out",
                            f"{G}/m2"], ("absent", "no VQA checkpoint")),
    ("train-init-and-encoder", ["vqa", "train", "--data", DS, "--init", MODEL,
                                "--crop-top", "0.2", "--out", f"{G}/m2"],
     ("--init", "--crop-top")),
    ("train-init-is-out", ["vqa", "train", "--data", DS, "--init", f"{MODEL}/model.pt",
                           "--out", MODEL], ("--init", "model.pt", "would write")),
    ("train-init-members", ["vqa", "train", "--data", DS, "--init", MODEL, "--members", "2",
                            "--out", f"{G}/m2"], ("--members", "1 answer head")),
    # vqa refusal
    ("refusal-model-missing", ["vqa", "refusal", "--model", f"{B}/absent"],
     ("absent", "no VQA checkpoint")),
    ("refusal-not-scene", ["vqa", "refusal", "--model", MODEL, "--data", DS],
     ("ds", "no scene family")),
    # vqa evaluate
    ("eval-model-missing", ["vqa", "evaluate", "--model", f"{B}/absent", "--data", DS,
                            "--split", "train"], ("absent", "no VQA checkpoint")),
    ("eval-model-text", ["vqa", "evaluate", "--model", f"{B}/ck-text", "--data", DS, "--split",
                         "train"], ("ck-text", "not a readable PyTorch checkpoint")),
    ("eval-model-zip", ["vqa", "evaluate", "--model", f"{B}/ck-zip", "--data", DS, "--split",
                        "train"], ("ck-zip", "not a readable PyTorch checkpoint")),
    ("eval-model-foreign-dict", ["vqa", "evaluate", "--model", f"{B}/ck-dict", "--data", DS,
                                 "--split", "train"], ("ck-dict", "not a whydrive VQA checkpoint")),
    ("eval-model-version", ["vqa", "evaluate", "--model", f"{B}/ck-v1", "--data", DS,
                            "--split", "train"], ("ck-v1", "version 1")),
    ("eval-model-empty", ["vqa", "evaluate", "--model", f"{B}/ck-empty", "--data", DS,
                          "--split", "train"], ("ck-empty", "empty")),
    ("eval-model-truncated", ["vqa", "evaluate", "--model", f"{B}/ck-truncated", "--data", DS,
                              "--split", "train"], ("ck-truncated", "not a readable")),
    ("eval-model-no-vocab", ["vqa", "evaluate", "--model", f"{B}/ck-no-vocab", "--data", DS,
                             "--split", "train"], ("ck-no-vocab", "'vocab'")),
    ("eval-data-no-rows", ["vqa", "evaluate", "--model", MODEL, "--data", f"{B}/ds-empty",
                           "--split", "train"], ("ds-empty/train.csv", "no rows")),
    ("eval-split-missing", ["vqa", "evaluate", "--model", MODEL, "--data", DS], "'test'"),
    ("eval-train-data-missing", ["vqa", "evaluate", "--model", MODEL, "--data", DS, "--split",
                                 "train", "--train-data", f"{B}/absent"],
     ("--train-data", "absent")),
    ("eval-out-is-file", ["vqa", "evaluate", "--model", MODEL, "--data", DS, "--split", "train",
                          "--out", f"{B}/afile"], ("afile", "is a file")),
    # vqa crossval
    ("crossval-folds-1", ["vqa", "crossval", "--data", DS, "--split", "train", "--folds", "1",
                          "--out", f"{G}/cv"], "--folds"),
    ("crossval-folds-too-many", ["vqa", "crossval", "--data", DS, "--split", "train", "--folds",
                                 "3", "--out", f"{G}/cv"], ("--folds", "2 segment(s)")),
    ("crossval-data-no-rows", ["vqa", "crossval", "--data", f"{B}/ds-empty", "--split", "train",
                               "--out", f"{G}/cv"], ("ds-empty/train.csv", "no rows")),
    ("crossval-model-kind", ["vqa", "crossval", "--data", DS, "--model", "huge", "--out",
                             f"{G}/cv"], "--model"),
    ("crossval-augment-style-alone", ["vqa", "crossval", "--data", DS, "--split", "train",
                                      "--augment-style", "strong", "--out", f"{G}/cv"],
     ("--augment-style", "--augment N")),
    ("crossval-epochs-0", ["vqa", "crossval", "--data", DS, "--split", "train", "--epochs",
                           "0", "--out", f"{G}/cv"], "--epochs"),
    ("crossval-lr-zero", ["vqa", "crossval", "--data", DS, "--split", "train", "--lr", "0",
                          "--out", f"{G}/cv"], "--lr"),
    # vqa faithfulness
    ("faith-every-0", ["vqa", "faithfulness", "--model", MODEL, "--drives", DRIVE, "--every",
                       "0", "--out", f"{G}/faith"], "--every"),
    ("faith-drive-not-drive", ["vqa", "faithfulness", "--model", MODEL, "--drives", f"{B}/junk",
                               "--out", f"{G}/faith"], ("junk", "not a drive log")),
    ("faith-model-foreign", ["vqa", "faithfulness", "--model", f"{B}/ck-dict", "--drives",
                             DRIVE, "--out", f"{G}/faith"], ("ck-dict", "not a whydrive VQA")),
    ("faith-drive-unfinished", ["vqa", "faithfulness", "--model", MODEL, "--drives",
                                f"{G}/drive-unfinished", "--out", f"{G}/faith"],
     ("drive-unfinished", "no finished episode")),
    # vqa ask
    ("ask-image-not-image", [*ASK, "--model", MODEL, "--image", f"{B}/text.jpg"],
     ("text.jpg", "not a readable image")),
    ("ask-image-truncated", [*ASK, "--model", MODEL, "--image", f"{B}/truncated.jpg"],
     ("truncated.jpg", "truncated")),
    ("ask-image-empty", [*ASK, "--model", MODEL, "--image", f"{B}/empty.png"],
     ("empty.png", "empty")),
    ("ask-image-missing", [*ASK, "--model", MODEL, "--image", f"{B}/absent.jpg"],
     ("absent.jpg", "no such image file")),
    ("ask-image-is-dir", [*ASK, "--model", MODEL, "--image", f"{B}/junk"],
     ("junk", "is a directory")),
    ("ask-model-missing", [*ASK, "--model", f"{B}/absent", "--image", f"{B}/ok.jpg"],
     ("absent", "no VQA checkpoint")),
    ("ask-model-text", [*ASK, "--model", f"{B}/ck-text", "--image", f"{B}/ok.jpg"],
     ("ck-text", "not a readable")),
    ("ask-default-model-absent", [*ASK, "--image", f"{B}/ok.jpg"],
     ("--model", "vqa-town01", "is not there", "vqa train")),
    ("ask-prev-truncated", [*ASK, "--model", MODEL, "--image", f"{B}/ok.jpg", "--prev-image",
                            f"{B}/truncated.jpg"], ("truncated.jpg", "truncated")),
    ("ask-prev-other-size", [*ASK, "--model", MODEL, "--image", f"{B}/ok.jpg", "--prev-image",
                             f"{B}/small.png"], ("small.png", "same size")),
    ("ask-question-empty", ["vqa", "ask", "--model", MODEL, "--image", f"{B}/ok.jpg",
                            "--question", "  "], "--question"),
    ("ask-nothing-to-ask", ["vqa", "ask", "--model", MODEL], "--image"),
    ("ask-batch-missing", ["vqa", "ask", "--model", MODEL, "--batch", f"{B}/absent.jsonl"],
     "absent.jsonl"),
    ("ask-batch-bad-json", ["vqa", "ask", "--model", MODEL, "--batch",
                            f"{B}/batch-json.jsonl"],
     ("batch-json.jsonl:2", "not valid JSON")),
    ("ask-batch-no-question", ["vqa", "ask", "--model", MODEL, "--batch",
                               f"{B}/batch-noq.jsonl"], "'question'"),
    ("ask-batch-bad-prev", ["vqa", "ask", "--model", MODEL, "--batch", f"{B}/batch-prev.jsonl"],
     ("batch-prev.jsonl:1", "truncated.jpg")),
    # serve (a repeated option takes its last value: each row overrides SERVE's)
    ("serve-port-in-use", [*SERVE, "--model", MODEL, "--port", "{port}"],
     ("--port", "{port}", "in use")),
    ("serve-port-range", [*SERVE, "--model", MODEL, "--port", "70000"], "--port"),
    ("serve-far-signals-no-traffic", [*SERVE, "--model", MODEL, "--far-signals"],
     "--far-signals with --traffic none"),
    ("serve-db-random", [*SERVE, "--model", MODEL, "--db", f"{B}/random.db"],
     ("random.db", "not a forensic log")),
    ("serve-db-other-tables", [*SERVE, "--model", MODEL, "--db", f"{B}/other.db"],
     ("other.db", "without a 'records' table")),
    ("serve-db-is-dir", [*SERVE, "--model", MODEL, "--db", f"{B}/junk"], "--db"),
    ("serve-model-missing", [*SERVE, "--model", f"{B}/absent"],
     ("absent", "no VQA checkpoint")),
    ("serve-model-zip", [*SERVE, "--model", f"{B}/ck-zip"], "ck-zip"),
    ("serve-default-model-absent", SERVE, ("--model", "vqa-town01", "vqa train")),
    ("serve-town-corrupt", [*SERVE, "--model", MODEL, "--town", f"{B}/town-corrupt.json"],
     "town-corrupt.json"),
    ("serve-drive-not-drive", [*SERVE, "--model", MODEL, "--drive", f"{B}/junk"],
     ("--drive", "junk", "not a drive log")),
    ("serve-agent-missing", [*SERVE, "--model", MODEL, "--agent", f"{B}/absent"],
     ("absent", "agent")),
    # log show / verify / export
    ("log-show-random-file", ["log", "show", "--db", f"{B}/random.db"],
     ("random.db", "not an SQLite database")),
    ("log-show-other-tables", ["log", "show", "--db", f"{B}/other.db"],
     ("other.db", "users")),
    ("log-show-missing", ["log", "show", "--db", f"{B}/absent.db"],
     ("absent.db", "no such file")),
    ("log-show-bad-time", ["log", "show", "--db", LOG, "--from", "yesterday"], "--from"),
    ("log-verify-random-file", ["log", "verify", "--db", f"{B}/random.db"],
     ("random.db", "not a forensic log")),
    ("log-verify-other-tables", ["log", "verify", "--db", f"{B}/other.db"],
     ("other.db", "not a forensic log")),
    ("log-verify-empty-file", ["log", "verify", "--db", f"{B}/empty.png"], ("empty.png", "empty")),
    ("log-verify-bad-head", ["log", "verify", "--db", LOG, "--head", "xyz"], "--head"),
    ("log-verify-pubkey-missing", ["log", "verify", "--db", LOG, "--pubkey",
                                   f"{B}/absent.pub"], ("--pubkey", "absent.pub", "no such file")),
    ("log-verify-pubkey-not-key", ["log", "verify", "--db", LOG, "--pubkey", f"{B}/text.jpg"],
     ("text.jpg", "not a public key")),
    ("log-verify-witness-not-witness", ["log", "verify", "--db", LOG, "--witness",
                                        f"{B}/text.jpg"], ("--witness", "text.jpg:1", "JSON")),
    ("log-key-missing", ["log", "key", "--key", f"{B}/absent.key"],
     ("absent.key", "no such file")),
    ("log-key-not-key", ["log", "key", "--key", f"{B}/text.jpg"], ("text.jpg", "signing key")),
    ("log-export-random-file", ["log", "export", "--db", f"{B}/random.db", "--out",
                                f"{G}/export/o.jsonl"], ("random.db", "not a forensic log")),
    ("log-export-format", ["log", "export", "--db", LOG, "--format", "xml", "--out",
                           f"{G}/o.xml"], "--format"),
    ("log-export-onto-db", ["log", "export", "--db", LOG, "--out", LOG],
     ("--out", "the --db itself")),
    ("log-export-out-dir", ["log", "export", "--db", LOG, "--out", f"{B}/junk"],
     ("junk", "is a directory")),
    # bench
    ("bench-sim-runs-0", ["bench", "sim", "--runs", "0"], "--runs"),
    ("bench-render-runs-0", ["bench", "render", "--runs", "0"], "--runs"),
    ("bench-vqa-runs-0", ["bench", "vqa", "--model", MODEL, "--runs", "0"], "--runs"),
    ("bench-vqa-model-foreign", ["bench", "vqa", "--model", f"{B}/ck-dict"],
     ("ck-dict", "not a whydrive VQA")),
    ("bench-vqa-default-absent", ["bench", "vqa"], ("--model", "vqa-town01", "vqa train")),
    # demo
    ("demo-out-is-file", ["demo", "--out", f"{B}/afile"], ("afile", "is a file")),
    ("demo-out-under-file", ["demo", "--out", f"{B}/afile/demo"],
     ("afile", "nothing can be written under it")),
    ("demo-seed-negative", ["demo", "--seed", "-1", "--out", f"{G}/demo"], "--seed"),
]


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
    before = _snapshot(ws)
    result = runner.invoke(app, [a.format(**fill) for a in args])
    assert isinstance(result.exception, SystemExit), result.exception
    assert result.exit_code == 2, result.output
    _assert_one_error_line(result.stderr, names, fill)
    assert "Traceback" not in result.output
    assert result.stdout == ""
    assert _snapshot(ws) == before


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
    before = _snapshot(ws)
    procs = [subprocess.Popen([str(WHYDRIVE), *[a.format(**fill) for a in rows[r][0]]],
                              cwd=ws / "cwd", env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for r in REAL_ROWS]
    for p, r in zip(procs, REAL_ROWS, strict=True):
        out, err = p.communicate(timeout=120)
        assert p.returncode == 2, err
        assert out == "" and "Traceback" not in err
        _assert_one_error_line(err, rows[r][1], fill)
    assert _snapshot(ws) == before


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
    from whydrive.drivelog.record import DEFAULT_AGENT, DriveConfig, _info, agent_path

    monkeypatch.chdir(tmp_path)
    assert agent_path(DEFAULT_AGENT) == AGENT_DIR
    assert agent_path("elsewhere/agent") == Path("elsewhere/agent")
    assert _info(DriveConfig(model=DEFAULT_AGENT))["model"] == "models/agent-town01"
