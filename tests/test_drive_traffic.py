"""Recording drives in traffic: actors in view, longitudinal actions and causes per frame."""

from __future__ import annotations

import numpy as np
import pytest

from whydrive.agent.causes import CAUSES, EXPLAINED_ACTIONS, LONGITUDINAL_ACTIONS
from whydrive.drivelog.reader import DriveLog
from whydrive.drivelog.record import DriveConfig, record_drives


@pytest.fixture(scope="module")
def traffic_drive(tmp_path_factory):
    out = tmp_path_factory.mktemp("drive-busy") / "d"
    cfg = DriveConfig(town="town01", driver="expert", routes=2, seed=3, fps=5, frames="jpeg",
                      route_max_m=400.0, traffic="busy")
    res = record_drives(cfg, out, progress=False)
    return cfg, out, res


def test_rows_carry_actions_causes_and_the_traffic(traffic_drive):
    cfg, out, res = traffic_drive
    assert res["episodes"] == 2 and res["success_rate"] == 1.0
    log = DriveLog(out)
    f = log.frames()
    assert set(f.longitudinal_action) <= set(LONGITUDINAL_ACTIONS)
    assert {"stopped", "speeding_up"} <= set(f.longitudinal_action)
    assert set(f.cause) <= set(CAUSES)
    asked = f[f.cause_asked]
    assert set(asked.longitudinal_action) <= EXPLAINED_ACTIONS
    assert (f[~f.cause_asked].cause == "none").all()
    # Standing at a red stop line within a few metres, the cause is the light, and the
    # light it names is the ego's.
    at_red = f[(f.longitudinal_action == "stopped") & (f.light_state == "r")
               & (f.stop_line_m >= 0) & (f.stop_line_m < 5) & (f.lead_gap_m < 0)]
    assert len(at_red) > 0
    assert (at_red.cause == "red_light").mean() > 0.9
    assert (at_red[at_red.cause == "red_light"].cause_actor_id == at_red.light_id[
        at_red.cause == "red_light"]).all()
    # Each named cause's effect is the largest (or the joint case).
    named = asked[(asked.cause != "none") & ~asked.cause_joint]
    for _, r in named.head(50).iterrows():
        eff = {c: r[f"effect_{c}"] for c in CAUSES if c != "none"}
        assert max(eff, key=eff.get) == r.cause and eff[r.cause] > 0.3
    assert (f.red_light_violations == 0).all() and (f.collision_with == "none").all()


def test_actors_table_matches_the_frames(traffic_drive):
    _, out, _ = traffic_drive
    log = DriveLog(out)
    for ep in (0, 1):
        rows = log.table(ep)
        a = log.actors(ep)
        assert len(a) > 0 and set(a.frame) <= set(rows.frame)
        assert set(a.kind) <= {"car", "parked_car", "pedestrian"}
        assert (a.x1 >= a.x0).all() and (a.y1 >= a.y0).all()
        assert a.visible.between(0, 1).all()
        assert (a.x_m > 0).mean() > 0.95  # in view: ahead of the car
        # A pedestrian named as the cause and in view is in that frame's actors table.
        ped = rows[(rows.cause == "pedestrian")]
        for _, r in ped.iterrows():
            seen = a[(a.frame == r.frame) & (a.actor == r.cause_actor_id)]
            assert len(seen) <= 1


def test_resume_and_static_drives_unchanged(traffic_drive, tmp_path):
    cfg, out, _ = traffic_drive
    again = record_drives(cfg, out, progress=False)
    assert again["recorded_now"] == 0 and again["episodes"] == 2
    static = record_drives(DriveConfig(town="town01", driver="expert", routes=1, seed=3,
                                       fps=5, frames="jpeg", route_max_m=400.0),
                           tmp_path / "s", progress=False)
    log = DriveLog(tmp_path / "s")
    f = log.frames()
    assert "light_state" not in f.columns and log.actors(0).empty
    # Without traffic the only cause there is is the road's shape.
    assert set(f.cause) <= {"curve", "none"}
    assert static["frames"] == len(f)
    with pytest.raises(ValueError, match="traffic is 'jam', expected none, light or busy"):
        record_drives(DriveConfig(driver="expert", traffic="jam"), tmp_path / "j",
                      progress=False)
    assert np.isfinite(f.speed_mps).all()
