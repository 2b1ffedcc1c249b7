import json
import math

import networkx as nx
import numpy as np
import pytest

from whydrive.world import Maneuver, Town
from whydrive.world.geometry import Arc
from whydrive.world.route import Route
from whydrive.world.town import PROP_KINDS


def arc_radii(town: Town) -> set[float]:
    return {round(p.radius, 3) for r in town.roads for p in r.pieces if isinstance(p, Arc)}


def test_town01_matches_carla_town1_scale(town01):
    assert len(town01.junctions) >= 12
    assert town01.n_curves >= 8
    assert town01.road_length_m >= 2000
    assert all(len(j.arms) == 3 for j in town01.junctions)


def test_town02_is_smaller_with_other_radii(town01, town02):
    assert town02.road_length_m < town01.road_length_m
    assert len(arc_radii(town02)) >= 2 and len(arc_radii(town01)) >= 2
    assert arc_radii(town02).isdisjoint(arc_radii(town01))


@pytest.mark.parametrize("name", ["town01", "town02"])
def test_curves_bend_both_ways_and_lanes_are_two_way(name):
    town = Town.named(name)
    road_arcs = [ln.piece for ln in town.lanes if ln.element in town.road_by_id
                 and isinstance(ln.piece, Arc)]
    assert any(a.ccw for a in road_arcs) and any(not a.ccw for a in road_arcs)
    for r in town.roads:
        assert sum(ln.element == r.id for ln in town.lanes) == 2 * len(r.pieces)


@pytest.mark.parametrize("name", ["town01", "town02"])
def test_all_five_maneuvers_occur_on_routes(name):
    town = Town.named(name)
    rng = np.random.default_rng(0)
    seen = set()
    for _ in range(40):
        seen |= {Maneuver.from_code(int(c)) for c in np.unique(Route.random(town, rng).maneuver)}
    assert seen == set(Maneuver)


@pytest.mark.parametrize("name", ["town01", "town02"])
def test_every_lane_reaches_every_other(name):
    assert nx.is_strongly_connected(Town.named(name).graph)


def test_right_hand_traffic(town01):
    # On a road running east, the forward lane lies south of the centre line.
    for r in town01.roads:
        p = r.pieces[0]
        if p.kind == "straight" and abs(p.heading_at(0)) < 1e-6:
            lane = next(ln for ln in town01.lanes if ln.element == r.id)
            assert math.isclose(lane.piece.start[1], p.start[1] - 1.75, abs_tol=1e-9)
            return
    pytest.fail("no eastward road in town01")


@pytest.mark.parametrize("seed,size", [(0, 3), (1, 5), (2, (7, 3)), (3, 6)])
def test_generated_towns_are_connected_and_valid(seed, size):
    town = Town.generate(seed, size)
    assert nx.is_strongly_connected(town.graph)
    assert all(len(j.arms) == 3 for j in town.junctions)
    assert Town.generate(seed, size).to_dict() == town.to_dict()  # reproducible
    Town.from_dict(json.loads(json.dumps(town.to_dict())))  # re-validates, overlap included


def test_props_of_every_kind_off_the_road(town01):
    kinds = {p.kind for p in town01.props}
    assert kinds == set(PROP_KINDS)
    pts, _ = town01.lane_samples(0.5)
    from whydrive.world.town import obb_distance

    for p in town01.props:
        assert obb_distance(pts[:, 0], pts[:, 1], p).min() >= town01.lane_width / 2


def test_json_round_trip(tmp_path, town02):
    path = town02.save(tmp_path / "t.json")
    again = Town.load(path)
    assert again.to_dict() == town02.to_dict()
    assert len(again.props) == len(town02.props)


def _broken(town: Town, edit) -> dict:
    d = json.loads(json.dumps(town.to_dict()))
    edit(d)
    return d


def test_unknown_version_is_refused(town02):
    d = _broken(town02, lambda d: d.update(version=99))
    with pytest.raises(ValueError, match="unknown version 99"):
        Town.from_dict(d, "bad.json")


def test_missing_field_is_named(town02):
    d = _broken(town02, lambda d: d["lanes"][3].pop("end"))
    with pytest.raises(ValueError, match=r"lanes\[3\] is missing field 'end'"):
        Town.from_dict(d, "bad.json")


def test_dangling_lane_is_named(town02):
    d = _broken(town02, lambda d: d["lanes"].pop(0))
    with pytest.raises(ValueError, match="is dangling"):
        Town.from_dict(d, "bad.json")


def test_lane_that_does_not_meet_its_successor_is_dangling(town02):
    def shift(d):
        d["lanes"][0]["piece"]["end"][0] += 0.5
    with pytest.raises(ValueError, match="lane .* is dangling: its end does not meet"):
        Town.from_dict(_broken(town02, shift), "bad.json")


def test_overlapping_roads_are_refused(town02):
    def overlap(d):
        # Put a copy of one road 2 m beside another.
        import copy
        r = copy.deepcopy(d["roads"][0])
        r["id"] = "copy"
        for p in r["pieces"]:
            for k in ("start", "end", "center"):
                if k in p:
                    p[k][1] += 2.0
        d["roads"].append(r)
    with pytest.raises(ValueError, match="road .* overlaps road"):
        Town.from_dict(_broken(town02, overlap), "bad.json")


def test_prop_on_the_road_is_refused(town02):
    def on_road(d):
        lane = d["lanes"][0]["piece"]
        d["props"][0].update(x=lane["start"][0], y=lane["start"][1])
    with pytest.raises(ValueError, match=r"props\[0\] .* stands on the road"):
        Town.from_dict(_broken(town02, on_road), "bad.json")
