import math

import numpy as np
import pytest

from whydrive.world.maneuver import Maneuver
from whydrive.world.route import (
    SAMPLE_M,
    LanePosition,
    Route,
    UnreachableGoal,
    nearest_lane,
    plan_lanes,
)
from whydrive.world.transforms import car_to_world, to_car_frame, to_car_frame_2d, world_to_car


def test_astar_route_joins_start_to_goal(town01):
    start = town01.lanes[0]
    goal = town01.lanes[40]
    gx, gy = goal.piece.point_at(goal.length / 2)
    sx, sy = start.piece.point_at(1.0)
    r = Route.plan(town01, (sx, sy, start.piece.heading_at(1.0)), (gx, gy))
    assert math.hypot(r.x[0] - sx, r.y[0] - sy) < 0.1
    assert math.hypot(r.x[-1] - gx, r.y[-1] - gy) < 0.1
    steps = np.hypot(np.diff(r.x), np.diff(r.y))
    assert steps.max() < SAMPLE_M * 1.5  # continuous: no jumps between lanes
    for a, b in zip(r.lanes, r.lanes[1:], strict=False):
        assert a.end == b.start


def test_astar_is_shortest(town01):
    import networkx as nx

    a, b = town01.lanes[5], town01.lanes[77]
    lanes = plan_lanes(town01, LanePosition(a, 0.0, 0.0), LanePosition(b, b.length, 0.0))
    dijkstra = nx.shortest_path_length(town01.graph, a.end, b.start, weight="weight")
    assert math.isclose(sum(ln.length for ln in lanes[1:-1]), dijkstra, rel_tol=1e-9)


def test_unreachable_goal_is_a_clear_error(town02, monkeypatch):
    g = town02.graph.copy()
    goal = town02.lanes[10]
    g.remove_edges_from(list(g.in_edges(goal.start)))
    monkeypatch.setitem(town02.__dict__, "graph", g)
    start = town02.lanes[30]
    with pytest.raises(UnreachableGoal, match="cannot be reached"):
        plan_lanes(town02, nearest_lane(town02, *start.piece.point_at(0.5)),
                   nearest_lane(town02, *goal.piece.point_at(goal.length / 2)))


def test_samples_carry_their_lane_maneuver(town01):
    r = Route.random(town01, np.random.default_rng(4))
    for i in range(0, len(r.x), 37):
        assert r.maneuver_at(i) == r.lanes[r.lane_index[i]].maneuver
    assert 200 <= r.length <= 2000


def test_junction_lookahead(town01):
    r = Route.random(town01, np.random.default_rng(1))
    k = int(np.argmax(r.in_junction))
    assert k > 10
    i = k - 10
    assert math.isclose(r.junction_ahead_m[i], r.s[k] - r.s[i], abs_tol=1e-9)
    branch = {Maneuver.GO_STRAIGHT: 0, Maneuver.TURN_LEFT_AT_JUNCTION: 1,
              Maneuver.TURN_RIGHT_AT_JUNCTION: 2}[r.maneuver_at(k)]
    assert r.branch_code[i] == branch


def test_waypoints_are_spaced_along_the_route(town01):
    r = Route.random(town01, np.random.default_rng(2))
    idx = r.waypoint_indices(100, 15, 2.5)
    assert len(idx) == 15
    assert np.allclose(np.diff(r.s[idx]), 2.5, atol=0.05)


def test_homogeneous_transform_hand_cases():
    # Car at (10, 5) facing north: a point 3 m north is 3 m ahead, 3 m west is 3 m left.
    pts = to_car_frame(np.array([[10.0, 8.0], [7.0, 5.0], [10.0, 5.0]]), 10.0, 5.0, math.pi / 2)
    assert np.allclose(pts, [[3.0, 0.0], [0.0, 3.0], [0.0, 0.0]])
    # Facing north-east, (1, 1) from the car is sqrt(2) straight ahead.
    assert np.allclose(to_car_frame(np.array([[1.0, 1.0]]), 0.0, 0.0, math.pi / 4),
                       [[math.sqrt(2), 0.0]])
    # Facing west, a point east of the car is behind it.
    assert np.allclose(to_car_frame(np.array([[2.0, 0.0]]), 0.0, 0.0, math.pi), [[-2.0, 0.0]])
    # The paper's matrix and its inverse.
    m = car_to_world(3.0, -2.0, 0.7, 1.5)
    assert np.allclose(m @ world_to_car(3.0, -2.0, 0.7, 1.5), np.eye(4))
    assert np.allclose(m[:3, 3], [3.0, -2.0, 1.5])


def test_fast_transform_equals_homogeneous():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-50, 50, (15, 2))
    out = np.zeros(30)
    to_car_frame_2d(pts[:, 0], pts[:, 1], 4.0, -7.0, 2.3, out)
    assert np.allclose(out.reshape(-1, 2), to_car_frame(pts, 4.0, -7.0, 2.3))
