"""The dataset builder on real recorded drives (small frames, to stay fast)."""

import csv
import json
import re

import pandas as pd
import pytest

from whydrive.dataset.build import BuildConfig, build_dataset
from whydrive.drivelog import DriveLog
from whydrive.drivelog.record import DriveConfig, record_drives
from whydrive.world.maneuver import MANEUVERS


@pytest.fixture(scope="module")
def drives(tmp_path_factory):
    root = tmp_path_factory.mktemp("drives")
    out = {}
    for town, routes in (("town01", 20), ("town02", 12)):
        cfg = DriveConfig(town=town, driver="expert", routes=routes, seed=7, width=64,
                          height=48, appearance="noon", frames="jpeg", route_min_m=300,
                          route_max_m=700)
        record_drives(cfg, root / town, workers=2, progress=False)
        out[town] = root / town
    return out


def rows(path):
    return list(csv.DictReader(open(path)))


def test_paper_split_counts_and_labels(drives, tmp_path):
    card = build_dataset([drives["town01"], drives["town02"]], tmp_path / "ds",
                         BuildConfig(protocol="paper", size="paper"))
    train, test = rows(tmp_path / "ds" / "train.csv"), rows(tmp_path / "ds" / "test.csv")
    assert len(train) == 250 and len(test) == 100
    for m in MANEUVERS:
        tr = [r for r in train if r["Category"] == m.value]
        te = [r for r in test if r["Category"] == m.value]
        assert len(tr) == 50 and len(te) == 20
        assert {r["Town"] for r in tr} == {"town01"}
        assert {r["Town"] for r in te} == {"town01", "town02"}
        segs = {}
        for r in tr:
            segs.setdefault(r["Segment"], []).append(int(re.search(r"_(\d+)\.jpg$",
                                                                   r["Path"]).group(1)))
        assert len(segs) == 5
        for frames in segs.values():  # 10 consecutive frames per segment
            assert sorted(frames) == list(range(min(frames), min(frames) + 10))
    # Every label is the drive log's ground truth for that frame.
    logs = {i: DriveLog(d) for i, d in enumerate([drives["town01"], drives["town02"]])}
    tables = {}
    for r in train + test:
        d, e, f = map(int, re.search(r"/d(\d+)_e(\d+)_(\d+)\.jpg$", r["Path"]).groups())
        if (d, e) not in tables:
            tables[(d, e)] = logs[d].table(e).set_index("frame")
        truth = tables[(d, e)].loc[f]
        assert truth["maneuver"] == r["Category"]
        assert (tmp_path / "ds" / r["Path"]).exists()
    # Train and test never share an episode.
    ep = lambda r: re.search(r"/(d\d+_e\d+)_", r["Path"]).group(1)  # noqa: E731
    assert not {ep(r) for r in train} & {ep(r) for r in test}
    assert card["counts"]["train"]["town01"] == {m.value: 50 for m in MANEUVERS}
    assert (tmp_path / "ds" / "examples.png").exists()


def test_build_is_byte_reproducible(drives, tmp_path):
    cfg = BuildConfig(protocol="neutral", size="500", seed=3)
    for name in ("a", "b"):
        build_dataset([drives["town01"], drives["town02"]], tmp_path / name, cfg)
    for f in ("vqa/train_questions.json", "vqa/test_annotations.json", "answers.json",
              "vocab.json", "card.json", "train.csv", "test_paraphrase.csv"):
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes(), f


def test_sized_split_is_balanced_and_questions_follow_the_protocol(drives, tmp_path):
    build_dataset([drives["town01"], drives["town02"]], tmp_path / "n",
                  BuildConfig(protocol="neutral", size="500", seed=1))
    train = rows(tmp_path / "n" / "train.csv")
    counts = pd.Series([r["Category"] for r in train]).value_counts() // 3
    # 100 per category, 80% train, 3 questions a frame, and the default boundary extras
    # (0.4 of the training frames: 32 more per category).
    assert set(counts) == {80 + 32}
    assert not any(re.search(r"\b(left|right|straight)\b", r["Question"].lower())
                   for r in train)
    para = rows(tmp_path / "n" / "test_paraphrase.csv")
    test = rows(tmp_path / "n" / "test.csv")
    assert [r["Path"] for r in para] == [r["Path"] for r in test]
    assert not {r["Question"] for r in para} & {r["Question"] for r in train}
    build_dataset([drives["town01"], drives["town02"]], tmp_path / "p",
                  BuildConfig(protocol="premise", size="paper"))
    prem = rows(tmp_path / "p" / "test.csv")
    assert len(prem) == 5 * 100 and sum(r["PremiseTrue"] == "0" for r in prem) == 400
    info = json.loads((tmp_path / "p" / "meta" / "info.json").read_text())
    assert info["format"] == "whydrive.dataset" and info["protocol"] == "premise"


def test_boundary_extra_adds_training_frames_near_maneuver_ends(drives, tmp_path):
    from whydrive.dataset.build import load_frames, segments

    srcs = [drives["town01"], drives["town02"]]
    build_dataset(srcs, tmp_path / "a", BuildConfig(protocol="neutral", size="200",
                                                    boundary_extra=0.0))
    build_dataset(srcs, tmp_path / "b", BuildConfig(protocol="neutral", size="200",
                                                    boundary_extra=0.5))
    a = {r["Path"] for r in rows(tmp_path / "a" / "train.csv")}
    b = {r["Path"] for r in rows(tmp_path / "b" / "train.csv")}
    assert a < b and len(b - a) == 5 * 16  # 32 training frames per category, half again
    def test_rows(ds):
        return [(r["Path"], r["Question"], r["Answer"]) for r in rows(tmp_path / ds / "test.csv")]

    assert test_rows("a") == test_rows("b")
    frames, _ = load_frames(srcs)
    seg = segments(frames, 2.0, 0.0).set_index(["drive", "episode", "frame"])
    for path in b - a:
        d, e, f = re.match(r".*/d(\d+)_e(\d+)_(\d+)\.jpg", path).groups()
        assert seg.loc[(int(d), int(e), int(f)), "edge_s"] < 0.5
    cats = pd.Series([r["Category"] for r in rows(tmp_path / "b" / "train.csv")
                      if r["Path"] in b - a])
    assert set(cats.value_counts() // 3) == {16}


def test_previous_frame_offset_is_time_and_recorded(drives, tmp_path):
    srcs = [drives["town01"], drives["town02"]]
    fps = DriveLog(drives["town01"]).fps
    for offset in (0.1, 0.3):
        out = tmp_path / f"o{offset}"
        build_dataset(srcs, out, BuildConfig(protocol="neutral", size="100",
                                             prev_offset_s=offset))
        info = json.loads((out / "meta" / "info.json").read_text())
        assert info["prev_offset_s"] == offset
        back = round(offset * fps)
        for r in rows(out / "train.csv"):
            f = int(re.match(r".*_(\d+)\.jpg", r["Path"]).group(1))
            p = int(re.match(r".*_(\d+)\.jpg", r["PrevPath"]).group(1))
            assert p == max(0, f - back)
            assert (out / r["PrevPath"]).exists()
