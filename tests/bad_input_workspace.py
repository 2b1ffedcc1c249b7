"""The workspace the bad-input table runs in (`tests/test_bad_inputs.py`): good artefacts
(a tiny trained checkpoint, a dataset, a drive, a signed log) beside bad ones, each bad
file named in the rows of `tests/bad_input_rows.py`."""

from __future__ import annotations

import csv
import hashlib
import json
import sqlite3
import zipfile
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from whydrive.paths import AGENT_DIR
from whydrive.world.town import Town

CATEGORIES = {"Go_straight": "Why is the car going straight?",
              "Turn_left": "Why is the car turning to the left?",
              "Turn_right": "Why is the car turning to the right?",
              "Turn_left_at_junction": "Why is the car turning left at T-junction?",
              "Turn_right_at_junction": "Why is the car turning right at T-junction?"}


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


def build_workspace(ws: Path) -> Path:
    """Every good and bad artefact of the table under `ws` (an empty directory)."""
    from whydrive.serve.forensic import ForensicLog
    from whydrive.vqa.recipes import TrainConfig, config_for
    from whydrive.vqa.train import train_vqa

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


def snapshot(root: Path) -> dict[str, str]:
    """Every file's hash and every directory, under `root`."""
    out = {}
    for p in sorted(root.rglob("*")):
        rel = str(p.relative_to(root))
        out[rel] = hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir"
    return out
