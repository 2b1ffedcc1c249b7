"""Faithfulness measures: hand-computed values, and the command on a real recorded drive."""

import json
import math

import pandas as pd
import pytest
from conftest import needs_shared
from typer.testing import CliRunner

from whydrive.cli import app
from whydrive.drivelog import DriveLog
from whydrive.vqa.faithfulness import sample_frames, summarize


def _frames(rows):
    cols = ("segment", "maneuver", "boundary", "pred", "mirror_pred", "blank_pred",
            "noise_pred", "shuf_pred")
    df = pd.DataFrame([dict(zip(cols, r, strict=True)) for r in rows])
    for k in ("conf", "blank_conf", "noise_conf", "shuf_conf"):
        df[k] = 0.5
    return df


def test_summary_hand_values():
    S, L, R = "go_straight", "turn_left", "turn_right"
    df = _frames([
        # segment, logged, boundary, answer, mirrored answer, blank, noise, shuffled
        ("a", S, True, S, S, S, S, L),
        ("a", S, False, S, S, S, S, S),
        ("a", S, False, L, L, S, S, S),   # wrong; mirror kept "left": not swapped
        ("a", S, True, S, S, S, S, S),
        ("b", L, True, L, R, S, S, S),
        ("b", L, False, L, R, S, S, L),
        ("b", L, True, R, L, S, S, S),    # wrong at a boundary; mirror swapped
        ("c", R, True, None, None, S, S, R),  # answer names no maneuver
    ])
    res = summarize(df)
    assert res["frames"] == 8
    assert res["agreement"] == pytest.approx(5 / 8)
    assert res["per_category"] == pytest.approx({S: 3 / 4, L: 2 / 3, R: 0.0})
    assert res["boundary_agreement"] == pytest.approx(3 / 5)
    assert res["interior_agreement"] == pytest.approx(2 / 3)
    # Mirror: rows 1, 2, 4, 5, 6, 7 swap as expected; row 3 does not; None never matches.
    assert res["mirror_swap_rate"] == pytest.approx(6 / 8)
    assert res["blank_accuracy"] == pytest.approx(4 / 8)
    assert res["chance"] == pytest.approx(4 / 8)
    assert res["balanced_blank_accuracy"] == pytest.approx((1 + 0 + 0) / 3)
    assert res["balanced_chance"] == pytest.approx(1 / 3)
    assert res["shuffled_accuracy"] == pytest.approx(5 / 8)
    assert res["balanced_agreement"] == pytest.approx((3 / 4 + 2 / 3 + 0) / 3)
    # Flips within segments: a: S->S->L->S (2 of 3), b: L->L->R (1 of 2), c: none.
    assert res["flip_rate"] == pytest.approx(3 / 5)


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    from whydrive.drivelog.record import DriveConfig, record_drives

    root = tmp_path_factory.mktemp("faith")
    record_drives(DriveConfig(town="town02", driver="expert", routes=1, seed=3, width=160,
                              height=120, appearance="noon", video=False, route_min_m=200,
                              route_max_m=300), root / "drive", progress=False)
    return root / "drive"


def test_sampled_frames_mark_segment_boundaries(drive):
    df = sample_frames([drive], every=1)
    log = DriveLog(drive)
    t = log.table(log.episodes[0]["episode"]).sort_values("frame")
    assert len(df) == len(t)
    assert list(df["maneuver"]) == list(t["maneuver"])
    changes = [i for i in range(1, len(t)) if t["maneuver"].iloc[i] != t["maneuver"].iloc[i - 1]]
    assert changes, "the route should hold more than one maneuver"
    for i in changes:
        assert df["segment"].iloc[i] != df["segment"].iloc[i - 1]
    # Boundary frames: the first two and the last two of each maneuver segment.
    n = len(t)
    expected = [i in (0, 1, n - 2, n - 1) or any(c - 2 <= i <= c + 1 for c in changes)
                for i in range(n)]
    assert list(df["boundary"]) == expected
    # Distance to the nearest change: zero on a change's first frame, positive before it.
    progress = list(t["progress_m"])
    for i in changes:
        assert df["change_m"].iloc[i] == pytest.approx(0.0)
        assert df["change_m"].iloc[i - 1] == pytest.approx(progress[i] - progress[i - 1])
    nearest = [min((progress[c] - progress[i] for c in changes), key=abs) for i in range(n)]
    assert list(df["change_m"]) == pytest.approx(nearest)


def test_agreement_by_distance_to_change():
    S, L = "go_straight", "turn_left"
    df = _frames([("a", S, False, S, S, S, S, S), ("a", S, True, L, L, S, S, S),
                  ("b", L, True, L, S, S, S, S), ("b", L, False, L, S, S, S, S),
                  ("b", L, False, S, S, S, S, S)])
    df["change_m"] = [-20.0, 0.5, -0.5, -5.0, -2.0]
    bins = {(b["from_m"], b["to_m"]): (b["frames"], b["agreement"])
            for b in summarize(df)["agreement_by_change_m"]}
    assert bins == {(-10.0, -3.0): (1, 1.0), (-3.0, -1.0): (1, 0.0), (-1.0, 0.0): (1, 1.0),
                    (0.0, 3.0): (1, 0.0), (None, -10.0): (1, 1.0)}


@needs_shared
def test_faithfulness_command_on_a_real_drive(drive, checkpoint, tmp_path):
    every = 7
    r = CliRunner().invoke(app, ["vqa", "faithfulness", "--model", str(checkpoint),
                                 "--drives", str(drive), "--out", str(tmp_path / "f"),
                                 "--every", str(every), "--json"])
    assert r.exit_code == 0, r.output
    res = json.loads(r.output.strip().splitlines()[-1])
    n = len(DriveLog(drive).frames())
    assert res["frames"] == math.ceil(n / every)
    for k in ("agreement", "mirror_swap_rate", "blank_accuracy", "shuffled_accuracy",
              "noise_accuracy", "flip_rate", "chance", "confidence", "blank_confidence"):
        assert 0.0 <= res[k] <= 1.0, k
    logged = set(DriveLog(drive).frames()["maneuver"])
    assert set(res["per_category"]) <= logged
    report = (tmp_path / "f" / "report.md").read_text()
    assert "timeline_strong" in report and "Disagreements" in report
    assert list((tmp_path / "f").glob("timeline_*.png"))
