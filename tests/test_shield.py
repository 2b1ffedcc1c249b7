"""The agent's safety shield: emergency braking on its observation, checked by hand, on the
committed agent's real actor and in the town where the actor alone hit a pedestrian."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from test_causes import CFG, scene  # tests/, this file's folder

from whydrive.agent.causes import causes_of, probe_for
from whydrive.agent.evaluate import run_episode
from whydrive.agent.policy import AgentDriver
from whydrive.agent.shield import (
    SHIELD_JSON,
    ShieldConfig,
    meetings,
    read_shield,
    shielded,
    write_shield,
)
from whydrive.config import EnvConfig, to_dict
from whydrive.paths import MODELS

SHIELD = ShieldConfig()
TRAFFIC_AGENT = MODELS / "agent-traffic"


def walking(o: np.ndarray, gap: float, lat: float, v_lat: float) -> np.ndarray:
    """`o` with its walker `gap` m ahead, `lat` m off the centre line (left +), walking
    `v_lat` m/s across (left +)."""
    o = o.copy()
    o[-23 + 16:-23 + 20] = (1, gap / 50, lat / 5, v_lat / 2)
    return o


def test_a_pedestrian_standing_close_ahead_is_braked_for_by_hand():
    # 4 m/s, someone standing 5 m ahead: stopping 1.5 m short needs 16 / (2 * 3.5) = 2.29
    # m/s^2, over the 2.0 trigger; the actor coasts (0.0), so the shield brakes for
    # 1.25 * 2.29 / 6 = 0.476 of full braking, steering untouched.
    o = scene(v=4.0, ped=5.0)
    (need, hazard, gap), = meetings(o, CFG, SHIELD)
    assert hazard == "pedestrian" and gap == pytest.approx(5.0, abs=1e-4)
    assert need == pytest.approx(16 / 7, rel=1e-3)
    out, why = shielded(np.array([0.2, 0.0], np.float32), o, CFG, SHIELD)
    assert why == "pedestrian"
    assert out[0] == pytest.approx(0.2) and out[1] == pytest.approx(-1.25 * 16 / 7 / 6, rel=1e-3)
    # The actor already braking harder: its command stands.
    hard = np.array([0.0, -0.8], np.float32)
    assert shielded(hard, o, CFG, SHIELD) == (hard, None)
    # The actor braking, but short of the 2.29 m/s^2 needed (-0.36: 2.16 m/s^2): with
    # headroom 1 the shield brakes for exactly what is needed, -2.29 / 6.
    soft = ShieldConfig(headroom=1.0)
    out, why = shielded(np.array([0.0, -0.36], np.float32), o, CFG, soft)
    assert why == "pedestrian" and out[1] == pytest.approx(-16 / 7 / 6, rel=1e-3)
    # Whatever the actor commands, the shield's command is never less braking.
    for throttle in np.linspace(-1, 1, 21):
        got = shielded(np.array([0.0, throttle], np.float32), o, CFG, SHIELD)[0][1]
        assert got <= throttle + 1e-6
    # 30 m ahead needs 0.28 m/s^2: the actor's to handle.
    assert shielded(np.array([0.0, 0.3], np.float32), scene(v=4.0, ped=30.0), CFG,
                    SHIELD)[1] is None


def test_a_walker_counts_only_on_a_course_that_meets_the_car():
    base = scene(v=5.0)
    # 3 m to the left, walking right at 1.5 m/s: inside the car's swept width (1.55 m) in
    # 0.97 s, out of it in 3.03 s; the car reaches their line (6 m) in 1.2 s.
    towards = walking(base, 6.0, 3.0, -1.5)
    (need, hazard, _), = meetings(towards, CFG, SHIELD)
    assert hazard == "walker" and need == pytest.approx(25 / 9, rel=1e-3)
    assert shielded(np.array([0.0, 0.5], np.float32), towards, CFG, SHIELD)[1] == "walker"
    # The same person walking away from the path: no meeting.
    assert meetings(walking(base, 6.0, 3.0, 1.5), CFG, SHIELD) == []
    # Walking towards it, but too slowly to be there before the car has passed (2.2 s
    # after the car's 7 m of length and their 1 s margin).
    assert meetings(walking(base, 6.0, 4.5, -0.3), CFG, SHIELD) == []


def test_lead_cars_parked_cars_and_standing_still():
    # Closing on a standing car 8 m ahead at 6 m/s: 36 / (2 * 6.5) = 2.77 m/s^2.
    o = scene(v=6.0, lead=8.0)
    assert meetings(o, CFG, SHIELD)[0][:2] == (pytest.approx(36 / 13, rel=1e-3), "lead_car")
    o[-23 + 2] = 0.0  # the lead car as fast as the ego: nothing to close
    assert meetings(o, CFG, SHIELD)[0][0] == 0.0
    # Parked cars are not the shield's (`SHIELD_HAZARDS`): however close, and whatever the
    # car's offset, it never holds the car behind one.
    park = scene(v=5.0)
    park[-23 + 12:-23 + 15] = (1, 2.0 / 50, 1.15 / 2)
    park[1] = -0.3
    assert meetings(park, CFG, SHIELD) == []
    park[0] = 0.0
    assert shielded(np.array([0.0, 0.5], np.float32), park, CFG, SHIELD)[1] is None
    # Standing, someone 1 m ahead, the actor moving off: held.
    out, why = shielded(np.array([0.0, 0.6], np.float32), scene(v=0.0, ped=1.0), CFG, SHIELD)
    assert why == "pedestrian" and out[1] == -1.0
    # Without traffic features there is nothing to check.
    bare = scene(v=4.0)[:3 + 2 * CFG.n_waypoints]
    assert meetings(bare, CFG, SHIELD) == []


@pytest.fixture(scope="module")
def shielded_agent(tmp_path_factory):
    d = tmp_path_factory.mktemp("agent") / "agent-traffic"
    shutil.copytree(TRAFFIC_AGENT, d)
    write_shield(d, SHIELD)
    return d


def test_a_directory_without_a_shield_drives_the_actor_alone(shielded_agent, tmp_path):
    bare_dir = tmp_path / "bare"
    shutil.copytree(shielded_agent, bare_dir)
    (bare_dir / SHIELD_JSON).unlink()
    driver = AgentDriver(bare_dir, EnvConfig(traffic="busy"))
    o = scene(v=6.0, ped=6.0)
    assert driver.shield is None
    np.testing.assert_array_equal(driver.action(o), driver.actor_action(o))
    driver.reset()
    driver.act(o)
    assert driver.last_shield is None


def test_the_shield_command_writes_keeps_refuses_and_removes(shielded_agent, tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    d = tmp_path / "agent"
    shutil.copytree(shielded_agent, d)
    cli = [str(Path(sys.executable).parent / "whydrive"), "agent", "shield", "--model", str(d)]

    def run(*args):
        return subprocess.run([*cli, *args], capture_output=True, text=True, timeout=120)

    assert run("--conflict-s", "2").returncode == 0
    assert run("--standoff-m", "2").returncode == 0  # keeps the conflict time given before
    assert read_shield(d) == ShieldConfig(standoff_m=2.0, conflict_s=2.0)
    for flag, value, said in (("--standoff-m", "inf", "--standoff-m is inf"),
                              ("--headroom", "0.5", "--headroom is 0.5; expected a finite "
                                                    "number at least 1")):
        res = run(flag, value)
        assert res.returncode == 2 and said in res.stderr, res.stderr
        assert read_shield(d) == ShieldConfig(standoff_m=2.0, conflict_s=2.0)  # untouched
    assert run("--off").returncode == 0 and read_shield(d) is None
    with pytest.raises(ValueError, match="field headroom is 0.5"):
        write_shield(d, ShieldConfig(headroom=0.5))
    assert not (d / SHIELD_JSON).exists()


def test_the_agent_drives_through_its_shield_and_its_causes_see_it(shielded_agent):
    driver = AgentDriver(shielded_agent, EnvConfig(traffic="busy"))
    bare = AgentDriver(shielded_agent, EnvConfig(traffic="busy"), shield=False)
    assert driver.shield == SHIELD and bare.shield is None
    # 6 m/s, someone standing 6 m ahead (4 m/s^2 to stop short): the committed actor alone
    # still commands throttle 0.12 (README), so the shield brakes.
    o = scene(v=6.0, ped=6.0)
    raw = driver.actor_action(o)
    want, why = shielded(raw, o, driver.env_config, SHIELD)
    assert raw[1] == pytest.approx(0.12, abs=0.01)
    assert why == "pedestrian" and want[1] < -0.8
    np.testing.assert_array_equal(driver.action(o), want)
    np.testing.assert_array_equal(bare.action(o), raw)
    driver.reset()
    np.testing.assert_array_equal(driver.act(o), want)
    assert driver.last_shield == why
    # The probe of the causes is the shielded driver: whatever the actor alone would do,
    # taking the pedestrian away takes the shield's brake away with it.
    c = causes_of(probe_for(driver.act), o, driver.env_config)
    assert c.cause == "pedestrian" and c.effects["pedestrian"] > 0.3
    assert c.throttle == pytest.approx(float(want[1]))


def test_route_64_of_town02_the_actor_alone_hits_a_pedestrian_the_shield_stops(
        shielded_agent):
    # README, the traffic agent's failures: on town02's route 64 a pedestrian walks into
    # the lane 5 m ahead while the actor brakes at -0.3 for a red light 43 m on.
    from whydrive.env.town_env import TownDriveEnv

    env = TownDriveEnv("town02", EnvConfig(traffic="busy"))
    try:
        results = {}
        for shield in (False, True):
            driver = AgentDriver(shielded_agent, env.config, shield=shield)
            results[shield] = run_episode(env, driver.act, seed=64, reset=driver.reset)
    finally:
        env.close()
    assert (results[False].outcome, results[False].collision_with) == ("collision",
                                                                       "pedestrian")
    assert results[False].shield_steps is None
    assert results[True].outcome == "goal"
    assert results[True].shield_steps.get("walker", 0) > 0


@pytest.mark.parametrize("text, match", [
    ("{", "not JSON"),
    ('{"format": "other", "version": 1, "config": {}}', "field format is not"),
    ('{"format": "whydrive.agent-shield", "version": 9, "config": {}}', "field version is 9"),
    ('{"format": "whydrive.agent-shield", "version": 1, "config": {"speed": 1}}',
     "unknown field 'speed'"),
    ('{"format": "whydrive.agent-shield", "version": 1, "config": {"standoff_m": -1}}',
     "standoff_m is -1"),
    ('{"format": "whydrive.agent-shield", "version": 1, "config": {"headroom": Infinity}}',
     "headroom is inf"),
])
def test_a_bad_shield_file_is_refused_naming_it(tmp_path, text, match):
    (tmp_path / SHIELD_JSON).write_text(text)
    with pytest.raises(ValueError, match=match) as e:
        read_shield(tmp_path)
    assert str(tmp_path / SHIELD_JSON) in str(e.value)


def test_the_shield_file_round_trips(tmp_path):
    assert read_shield(tmp_path) is None
    cfg = ShieldConfig(standoff_m=2.0)
    write_shield(tmp_path, cfg)
    assert read_shield(tmp_path) == cfg
    assert json.loads((tmp_path / SHIELD_JSON).read_text())["version"] == 1


def test_a_dashboard_record_names_the_hazard_the_shield_braked_for():
    from whydrive.serve.engine import Snapshot, jpeg

    frame = np.zeros((8, 8, 3), np.uint8)
    info = {"t_s": 1.0, "x": 0.0, "y": 0.0, "yaw": 0.0, "speed_mps": 3.0, "steering": 0.0,
            "throttle": -0.6, "maneuver": "go_straight", "longitudinal_action": "stopping"}
    assert "shield" not in Snapshot(1, frame, jpeg(frame), info).state()
    state = Snapshot(1, frame, jpeg(frame), {**info, "shield": "walker"}).state()
    assert state["shield"] == "walker" and state["throttle"] == -0.6


def test_in_traffic_the_commands_default_to_the_traffic_agent_with_its_shield(tmp_path,
                                                                               monkeypatch):
    import subprocess
    import sys
    from pathlib import Path

    from whydrive.cli.checks import _default_agent
    from whydrive.drivelog.drive_config import (
        DEFAULT_TRAFFIC_AGENT,
        DriveConfig,
        agent_path,
        drive_info,
    )
    from whydrive.paths import AGENT_DIR, TRAFFIC_AGENT_DIR

    assert read_shield(TRAFFIC_AGENT_DIR) == ShieldConfig()  # the committed agent has one
    monkeypatch.chdir(tmp_path)
    # Where the working directory has no models/ folder: the committed agents.
    assert agent_path(DEFAULT_TRAFFIC_AGENT) == TRAFFIC_AGENT_DIR
    assert _default_agent() == AGENT_DIR and _default_agent("busy") == TRAFFIC_AGENT_DIR
    # A drive records the shield it drove with.
    info = drive_info(DriveConfig(driver="agent", model=DEFAULT_TRAFFIC_AGENT, traffic="busy"))
    assert info["shield"] == to_dict(ShieldConfig())
    assert "shield" not in drive_info(DriveConfig(driver="agent", model="models/agent-town01"))
    # `driver eval` in traffic without --model: the traffic agent, its shield reported.
    res = subprocess.run([str(Path(sys.executable).parent / "whydrive"), "driver", "eval",
                          "--driver", "agent", "--town", "town02", "--traffic", "busy",
                          "--routes", "1", "--seed", "64", "--json"], capture_output=True,
                         text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert out["success_rate"] == 1.0 and out["shield"]["steps_by_hazard"]["walker"] > 0
