"""Longitudinal actions and causes by intervention, on the expert's real policy."""

from __future__ import annotations

import numpy as np
import pytest

from whydrive.agent.causes import (
    HAZARDS,
    LongitudinalLabeller,
    causes_of,
    present_hazards,
    probe_for,
    remove_hazard,
)
from whydrive.agent.expert import ExpertDriver
from whydrive.config import EnvConfig
from whydrive.env.hazards import HAZARD_ABSENT, N_HAZARD

CFG = EnvConfig(traffic="busy")
LIMIT = 30 / 3.6


def scene(v=0.0, lead=None, light=None, walker=None, ped=None, parked=None, bend=0.0):
    """An observation by hand: speed v, on the lane centre, waypoints straight ahead (or on
    a circle of curvature `bend`), and the hazards given (distances in metres)."""
    o = np.zeros(3 + 2 * CFG.n_waypoints + N_HAZARD, np.float32)
    o[0] = v
    s = np.arange(1, CFG.n_waypoints + 1) * CFG.waypoint_spacing_m
    if bend:
        wp = np.column_stack([np.sin(s * bend) / bend, (1 - np.cos(s * bend)) / bend])
    else:
        wp = np.column_stack([s, np.zeros_like(s)])
    o[3:3 + 2 * CFG.n_waypoints] = wp.ravel()
    h = HAZARD_ABSENT.copy()
    h[15] = LIMIT / 15
    if lead is not None:
        h[0:3] = (1, lead / 50, -v / 15)  # standing
    if light is not None:
        h[3:8] = (1, light[0] / 100, 0, 0, 0)
        h[5 + "Gyr".index(light[1])] = 1
    if walker is not None:
        h[16:20] = (1, walker / 50, 0.1, -0.6)  # walking right across the path
    if ped is not None:
        h[8:12] = (1, ped / 50, 0.0, 0.0)
    if parked is not None:
        h[12:15] = (1, parked / 50, 0.5 / 2)  # leaves 0.5 m: no way past
    o[-N_HAZARD:] = h
    return o


@pytest.fixture
def probe():
    return probe_for(ExpertDriver(CFG).act)


def test_behind_a_stopped_car_at_a_red_light_with_someone_crossing(probe):
    # Standing where it keeps behind a stopped car (2.5 m back, here 2.4), which waits at
    # a red light 12 m ahead while someone crosses 10 m ahead: by hand, without the car
    # the ego would move up towards the light and the crossing (a cause); with the light
    # green or nobody crossing, the car ahead still stands (no change).
    o = scene(v=0.0, lead=2.4, light=(12.0, "r"), walker=10.0)
    assert set(present_hazards(o, CFG)) == {"lead_car", "red_light", "pedestrian"}
    c = causes_of(probe, o, CFG)
    assert c.cause == "lead_car" and not c.joint
    assert c.throttle < 0  # it holds the brake
    assert c.effects["lead_car"] > 0.3
    assert abs(c.effects["red_light"]) < 0.05 and abs(c.effects["pedestrian"]) < 0.05
    assert c.effects["parked_car"] == 0.0 and c.effects["curve"] == 0.0


def test_each_hazard_alone_is_the_cause(probe):
    assert causes_of(probe, scene(light=(1.0, "r")), CFG).cause == "red_light"
    assert causes_of(probe, scene(light=(1.0, "y")), CFG).cause == "red_light"
    assert causes_of(probe, scene(v=4.0, walker=8.0), CFG).cause == "pedestrian"
    assert causes_of(probe, scene(v=0.0, ped=3.2), CFG).cause == "pedestrian"
    assert causes_of(probe, scene(v=0.0, parked=2.6), CFG).cause == "parked_car"
    assert causes_of(probe, scene(v=8.0, lead=10.0), CFG).cause == "lead_car"
    # Slowing for a tight bend (8 m radius): straightening it lets the car go on.
    bend = causes_of(probe, scene(v=7.5, bend=1 / 8.25), CFG)
    assert bend.cause == "curve" and bend.effects["curve"] > 0.3
    # Green light, nothing in the way, straight road, at the limit: nothing to explain.
    free = causes_of(probe, scene(v=LIMIT - 0.4, light=(30.0, "G")), CFG)
    assert free.cause == "none" and all(v == 0.0 for v in free.effects.values())


def test_two_hazards_each_enough_are_found_together(probe):
    # At the red stop line with someone crossing beyond it: either alone keeps the car
    # there (it waits at the line for someone beyond it), so neither removal alone
    # changes anything; removing both does, and each alone holds the car.
    c = causes_of(probe, scene(light=(1.0, "r"), walker=6.0), CFG)
    assert c.joint and c.cause in ("red_light", "pedestrian")
    assert max(abs(v) for v in c.effects.values()) < 0.05


def test_waiting_at_the_red_line_the_light_is_the_cause(probe):
    # Stopped 2 m short of the red stop line for someone crossing 3 m ahead: without them
    # the car rolls up to the line (a command 0.7 towards going, the old rule's cause) and
    # waits there for the light, so the light is what it waits for. 10 m from the line,
    # the same pedestrian is the cause.
    at_line = scene(light=(2.0, "r"), walker=3.0)
    c = causes_of(probe, at_line, CFG)
    assert c.throttle < 0 and c.effects["pedestrian"] > 0.3
    assert c.cause == "red_light" and c.joint
    held = causes_of(probe, remove_hazard(at_line, "pedestrian", CFG), CFG)
    assert held.throttle > 0  # rolls up to the line, no further: still a red light ahead
    far = causes_of(probe, scene(light=(10.0, "r"), walker=3.0), CFG)
    assert far.cause == "pedestrian" and not far.joint
    # With the light green the pedestrian is the cause wherever the car is.
    assert causes_of(probe, scene(light=(2.0, "G"), walker=3.0), CFG).cause == "pedestrian"


def test_removals_touch_only_their_hazard():
    o = scene(v=3.0, lead=9.0, light=(20.0, "r"), walker=7.0, ped=5.0, parked=12.0,
              bend=1 / 30)
    for h in HAZARDS:
        r = remove_hazard(o, h, CFG)
        assert h not in present_hazards(r, CFG)
        changed = np.flatnonzero(r != o)
        if h == "curve":
            assert changed.min() >= 3 and changed.max() < 3 + 2 * CFG.n_waypoints
        else:
            assert changed.min() >= len(o) - N_HAZARD
        assert set(present_hazards(r, CFG)) == set(present_hazards(o, CFG)) - {h}
    with pytest.raises(ValueError, match="hazard is 'dog', expected one of"):
        remove_hazard(o, "dog", CFG)


def test_the_probe_leaves_the_expert_as_it_was():
    d = ExpertDriver(CFG)
    yellow = scene(v=8.0, light=(40.0, "y"))
    probe = probe_for(d.act)
    before = dict(vars(d))
    causes_of(probe, yellow, CFG)
    assert vars(d) == before


def _labels(speeds):
    lab = LongitudinalLabeller()
    return [lab.update(v) for v in speeds]


def test_longitudinal_actions_from_speed():
    dt = 1 / 30
    t = np.arange(0, 6, dt)
    start = _labels(np.minimum(1.5 * t, 6.0))  # from a halt at 1.5 m/s^2 to 6 m/s
    assert start[0] == "stopped" and "starting" in start[:60]
    assert start[-1] == "keeping_speed" and "speeding_up" in start
    brake = _labels(np.maximum(6.0 - 3.0 * t, 0.0))  # 3 m/s^2 to a halt in 2 s
    assert brake[-1] == "stopped"
    assert "stopping" in brake[20:60] and "speeding_up" not in brake
    gentle = _labels(8.0 - 0.8 * t)  # 0.8 m/s^2 from 8 m/s: 10 s from a halt
    assert gentle[-1] == "slowing_down"
    # Holding a speed with small corrections (+-0.1 m/s at 2 Hz) never flickers.
    noisy = _labels(7.0 + 0.1 * np.sin(2 * np.pi * 2 * np.arange(0, 10, dt)))
    assert set(noisy[30:]) == {"keeping_speed"}
