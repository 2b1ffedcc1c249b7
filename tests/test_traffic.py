"""Traffic: SUMO really runs (libsumo), on the towns' own networks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from whydrive.world.sumo_net import TICKS_PER_SUMO_STEP, SumoNet, curb_strip, lane_index
from whydrive.world.town import Prop, Town, obb_distance
from whydrive.world.traffic import (
    CAR,
    PARKED_CAR,
    PEDESTRIAN,
    Traffic,
    TrafficConfig,
)


@pytest.fixture(scope="session")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("sumo-cache")


@pytest.fixture(scope="session")
def generated() -> Town:
    # Seed 5 has roads that loop back to their own junction (cut in two for SUMO).
    return Town.generate(5, 5)


# ---- config -------------------------------------------------------------------------------


def test_presets_and_bad_input():
    assert TrafficConfig() == TrafficConfig.preset("none")
    assert TrafficConfig.preset("none").is_none
    busy = TrafficConfig.preset("busy")
    assert busy.cars >= 20 and busy.pedestrians + busy.jaywalkers >= 20 and busy.lights
    assert busy.with_counts(cars=3).cars == 3
    with pytest.raises(ValueError, match="expected one of none, light, busy"):
        TrafficConfig.preset("rush")
    with pytest.raises(ValueError, match="cars is -1, expected a whole number"):
        TrafficConfig(cars=-1)
    with pytest.raises(ValueError, match="green_s .* expected \\(low, high\\)"):
        TrafficConfig(green_s=(9.0, 3.0))


def test_none_starts_nothing(town01):
    tr = Traffic.create(town01)
    assert tr.net is None and tr._api is None
    for _ in range(10):
        tr.step(0.0, 0.0, 0.0, 5.0)
    assert len(tr.actors()) == 0 and tr.lights() == () and tr.crossings == ()
    assert tr.light_for_lane(lane_index(town01.lanes[0])) is None
    tr.close()


# ---- the network --------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["town01", "town02", "generated"])
def test_sumo_lanes_follow_whydrive_lanes(name, town01, town02, generated, cache):
    town = {"town01": town01, "town02": town02, "generated": generated}[name]
    net = SumoNet.build(town, cache=cache)
    dev = net.deviation()
    assert set(dev) == {lane_index(ln) for ln in town.lanes}  # every lane, connectors too
    assert max(dev.values()) < 0.3
    # Stop lines sit where whydrive's approach lanes enter their junction.
    for a in net.approaches:
        end = town.network.get_lane(a.lane).position(town.network.get_lane(a.lane).length, 0)
        assert math.dist(end, a.stop_line) < 0.05
    # And back: a point along a SUMO lane maps to the whydrive lane it was exported from.
    for ln in town.lanes:
        for span in net.spans[lane_index(ln)]:
            mid = (span.start + span.end) / 2
            assert net.whydrive_lane(span.lane, mid) == lane_index(ln)


def test_network_is_cached(town02, cache):
    a = SumoNet.build(town02, cache=cache)
    mtime = a.path.stat().st_mtime_ns
    assert SumoNet.build(town02, cache=cache).path.stat().st_mtime_ns == mtime


# ---- lights -------------------------------------------------------------------------------


def test_conflicting_approaches_never_green_together(town01, cache):
    # At a T-junction every two approaches conflict (a straight crosses the opposite left
    # turn; the side road's turns cross or merge with both), so at most one may be non-red.
    with Traffic.create(town01, TrafficConfig(lights=True), seed=4, cache=cache) as tr:
        lights = tr.lights()
        assert len(lights) == sum(len(j.arms) for j in town01.junctions)
        api = tr._api
        walk_links = {}
        for jid in tr._tls_ids:
            links = api.trafficlight.getControlledLinks(jid)
            walk_links[jid] = [i for i, g in enumerate(links) if g and g[0][0].startswith(":")]
        seen = {(lt.junction, lt.lane): set() for lt in lights}
        walked = set()
        for _ in range(int(max(tr.cycles.values()) / (1 / 30)) + 60):
            tr.step()
            by_junction: dict[str, list[str]] = {}
            for lt in tr.lights():
                by_junction.setdefault(lt.junction, []).append(lt.state)
                seen[(lt.junction, lt.lane)].add(lt.state)
            for jid, states in by_junction.items():
                assert sum(s != "r" for s in states) <= 1, (jid, states)
                sumo = api.trafficlight.getRedYellowGreenState(jid)
                if any(sumo[i] == "G" for i in walk_links[jid]):
                    # The walk phase: every approach red.
                    assert set(states) == {"r"}, (jid, states)
                    walked.add(jid)
        assert all(s == {"G", "y", "r"} for s in seen.values())
        assert walked == set(tr._tls_ids)
        cycles, offsets = dict(tr.cycles), dict(tr.offsets)
    with Traffic.create(town01, TrafficConfig(lights=True), seed=5, cache=cache) as tr:
        assert tr.cycles != cycles and tr.offsets != offsets
        assert len(set(tr.cycles.values())) > 1  # cycle lengths differ between junctions


def _ego_wait(town, cache, signals: str, seed: int) -> tuple[float, list[int]]:
    """The ego drives up to the last approach of the first junction (40 m at 5 m/s) and
    waits 3 m before its stop line, with no other car in town: the seconds it waits for
    green, and the approaches that were green in the meantime (in order)."""
    cfg = TrafficConfig(lights=True, signals=signals)
    with Traffic.create(town, cfg, seed=seed, cache=cache) as tr:
        jid = tr._tls_ids[0]
        h = [lt for lt in tr.lights() if lt.junction == jid][-1].heading
        sl = [lt for lt in tr.lights() if lt.junction == jid][-1].stop_line
        others: list[int] = []
        for k in range(int(120 * 30)):
            back = max(40.0 - 5.0 * k / 30, 3.0)
            tr.step(sl[0] - math.cos(h) * (back + 2.5), sl[1] - math.sin(h) * (back + 2.5), h,
                    5.0 if back > 3.0 else 0.0)
            now = [lt.state for lt in tr.lights() if lt.junction == jid]
            if back == 3.0:
                if now[-1] == "G":
                    return k / 30 - 37.0 / 5.0, others
                g = [i for i, st in enumerate(now) if st == "G"]
                if g and (not others or others[-1] != g[0]):
                    others.append(g[0])
        raise AssertionError("the ego's light never turned green")


def test_actuated_signals_skip_empty_approaches_and_serve_the_ego(town01, cache):
    waits = {"actuated": [], "fixed": []}
    served = []
    for seed in range(4):
        for signals in waits:
            w, others = _ego_wait(town01, cache, signals, seed)
            waits[signals].append(w)
            if signals == "actuated":
                served.append(others)
    # The ego's demand is seen: once it waits, at most the green already running finishes
    # (an approach nobody waits at gets no more than its minimum), and no approach nobody
    # waits at is served after that.
    assert all(len(o) <= 1 for o in served), served
    assert sum(waits["actuated"]) < sum(waits["fixed"]), waits
    with pytest.raises(ValueError, match="signals is 'smart', expected 'actuated' or 'fixed'"):
        TrafficConfig(signals="smart")


def _walk_runs(town, cache, cfg: TrafficConfig, seconds: float = 120.0) -> list[int]:
    """Ticks each walk phase lasted, over all junctions."""
    with Traffic.create(town, cfg, seed=2, cache=cache) as tr:
        api = tr._api
        walk = {j: [i for i, g in enumerate(api.trafficlight.getControlledLinks(j))
                    if g and g[0][0].startswith(":")] for j in tr._tls_ids}
        runs, cur = [], dict.fromkeys(tr._tls_ids, 0)
        for _ in range(int(seconds * 30)):
            tr.step()
            for j in tr._tls_ids:
                st = api.trafficlight.getRedYellowGreenState(j)
                if any(st[i] == "G" for i in walk[j]):
                    cur[j] += 1
                elif cur[j]:
                    runs.append(cur[j])
                    cur[j] = 0
        return runs


def test_walk_phase_only_when_someone_waits_to_cross(town01, cache):
    # Nobody walks: every walk phase is cut at once (the push-button is never pressed): it
    # shows for the one SUMO step it began on (two, for a junction that starts in it).
    empty = _walk_runs(town01, cache, TrafficConfig(lights=True))
    assert empty and max(empty) <= 2 * TICKS_PER_SUMO_STEP, empty
    # With pedestrians some walk phases run their full length (at least 6 s).
    busy = _walk_runs(town01, cache, TrafficConfig(lights=True, pedestrians=22))
    assert max(busy) >= 6 * 30 * 0.98, busy
    # Fixed signals: every walk phase runs its full length.
    fixed = _walk_runs(town01, cache, TrafficConfig(lights=True, signals="fixed"))
    short = [r for r in fixed if r < 6 * 30 * 0.98]
    assert len(short) <= len(town01.junctions), fixed  # a junction may start mid-walk


def test_light_for_lane(town01, cache):
    with Traffic.create(town01, TrafficConfig(lights=True), seed=0, cache=cache) as tr:
        for lt in tr.lights():
            assert tr.light_for_lane(lt.lane) == lt
            lane = town01.network.get_lane(lt.lane)
            assert math.dist(lane.position(lane.length, 0), lt.stop_line) < 0.05
            # The light stands on the approach's right curb, a few metres before the line.
            assert lt.prop >= 0 and town01.props[lt.prop].kind == "traffic_light"
            assert math.dist(lt.position, lt.stop_line) < 6.0
            for c in [ln for ln in town01.lanes if ln.start == lt.lane[1]]:
                assert tr.light_for_lane(lane_index(c)).lane == lt.lane
        mid_block = [ln for ln in town01.lanes if ln.element in town01.road_by_id
                     and tr.light_for_lane(lane_index(ln)) is None]
        assert mid_block


# ---- cars ---------------------------------------------------------------------------------


def test_same_seed_same_traffic_bit_for_bit(town01, cache):
    def run(seed: int) -> list:
        out = []
        with Traffic.create(town01, "busy", seed=seed, cache=cache) as tr:
            for k in range(240):
                # An ego driving up the first road, as the env will move it.
                tr.step(1.75 + 0.0, 130.0 + 0.3 * k, math.pi / 2, 9.0)
                a = tr.actors()
                out.append(np.concatenate([a.x, a.y, a.yaw, a.speed, a.active]))
                out.append(np.array([ord(lt.state) for lt in tr.lights()]))
        return out

    a, b, c = run(11), run(11), run(12)
    assert all(np.array_equal(u, v) for u, v in zip(a, b, strict=True))
    assert not all(np.array_equal(u, v) for u, v in zip(a, c, strict=True))


def test_actor_layout(town01, cache):
    cfg = TrafficConfig.preset("busy")
    with Traffic.create(town01, cfg, seed=1, cache=cache) as tr:
        a = tr.actors()
        assert len(a) == cfg.n_actors
        assert list(a.kind) == ([CAR] * cfg.cars + [PARKED_CAR] * cfg.parked_cars
                                + [PEDESTRIAN] * (cfg.pedestrians + cfg.jaywalkers))
        assert a.active.all() and np.array_equal(a.id, np.arange(len(a)))
        assert not a.x.flags.writeable
        tr.step()
        b = tr.actors()
        assert not np.array_equal(a.x, b.x)  # a stays as it was
        rec = b.records()
        assert np.array_equal(rec["x"], b.x) and rec.dtype.names[:3] == ("id", "kind", "active")


def test_lane_of_follows_the_cars(generated, cache):
    with Traffic.create(generated, TrafficConfig(cars=12, lights=True), seed=1,
                        cache=cache) as tr:
        seen = set()
        for _ in range(900):
            tr.step()
            if tr.tick % (2 * TICKS_PER_SUMO_STEP):  # lane_of is of SUMO's last step
                continue
            a = tr.actors()
            for slot in range(12):
                lane, s = tr.lane_of(slot)
                seen.add(lane)
                # lane_of names the lane and where along it the car's front bumper is.
                p = generated.network.get_lane(lane).position(s, 0)
                front = (a.x[slot] + a.length[slot] / 2 * math.cos(a.yaw[slot]),
                         a.y[slot] + a.length[slot] / 2 * math.sin(a.yaw[slot]))
                assert math.dist(p, front) < 0.05
        elements = {generated.lane_by_id[generated.graph.edges[a, b]["lane"]].element
                    for a, b, _ in seen}
        assert elements & set(generated.junction_by_id)  # through junctions too
        split = {r.id for r in generated.roads if r.start == r.end}
        assert elements & split  # and along roads cut in two for SUMO


def test_car_stops_behind_standing_ego(town01, cache):
    cfg = TrafficConfig(cars=6)
    with Traffic.create(town01, cfg, seed=2, cache=cache) as tr:
        for _ in range(30):
            tr.step()
        # A car on a lane with room ahead: the ego stands there, 25 m in front of it.
        for slot in range(cfg.cars):
            lane, s = tr.lane_of(slot)
            hl = town01.network.get_lane(lane)
            if hl.length - s > 35 and lane[0][:-1] == lane[1][:-1]:
                break
        else:
            pytest.fail("no car with 35 m of lane ahead")
        ex, ey = hl.position(s + 25.0, 0)
        eyaw = float(hl.heading_at(s + 25.0))
        for _ in range(15 * 30):
            tr.step(ex, ey, eyaw, 0.0)
        a = tr.actors()
        gap = math.hypot(a.x[slot] - ex, a.y[slot] - ey) - (a.length[slot] + 5.0) / 2
        assert a.speed[slot] < 0.05
        assert 0.5 < gap < 6.0


def test_parked_cars_off_the_driving_line_and_off_junctions(town01):
    cfg = TrafficConfig(parked_cars=20)
    tr = Traffic.create(town01, cfg, seed=3)
    assert tr._api is None  # parked cars alone need no SUMO
    a = tr.actors()
    assert (a.kind == PARKED_CAR).all() and (a.speed == 0).all()
    pts, _ = town01.lane_samples(0.5)
    for k in range(len(a)):
        box = Prop("parked", a.x[k], a.y[k], a.yaw[k], a.length[k], a.width[k], 1.5)
        near = np.abs(pts[:, 0] - a.x[k]) + np.abs(pts[:, 1] - a.y[k]) < 20
        # Its road-side flank keeps parked_inset_m off every lane centre, and its curb-side
        # flank stays on the curb strip, off the walkway where SUMO's pedestrians go.
        assert obb_distance(pts[near, 0], pts[near, 1], box).min() > cfg.parked_inset_m - 0.05
        c, s = math.cos(box.yaw), math.sin(box.yaw)
        for u, v in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
            cx = box.x + u * box.length / 2 * c - v * box.width / 2 * s
            cy = box.y + u * box.length / 2 * s + v * box.width / 2 * c
            d = np.hypot(pts[near, 0] - cx, pts[near, 1] - cy).min()
            assert d < town01.lane_width / 2 + curb_strip(town01) + 0.05
        for j in town01.junctions:
            assert math.dist((a.x[k], a.y[k]), j.center) > j.half_size + 12.0
        for p in town01.props:
            if abs(p.x - a.x[k]) + abs(p.y - a.y[k]) < 15:
                assert obb_distance(np.array([p.x]), np.array([p.y]), box)[0] > 0.1
    tr.close()


# ---- pedestrians --------------------------------------------------------------------------


def test_pedestrians_walk_at_their_speed_and_cross_on_walk(town01, cache):
    cfg = TrafficConfig(pedestrians=20, jaywalkers=3, lights=True)
    with Traffic.create(town01, cfg, seed=0, cache=cache) as tr:
        api = tr._api
        speeds, start = [], tr.actors()
        crossings_entered, prev = 0, {}
        steps = []
        for k in range(45 * 30):
            tr.step()
            speeds.append(tr.actors().speed)
            if tr.tick % TICKS_PER_SUMO_STEP == 0:
                steps.append(k)
            if k % 3:
                continue
            for pid in tr._ped_ids:
                lane = api.person.getLaneID(pid)
                if lane.startswith(":") and "_c" in lane and prev.get(pid) != lane:
                    # Stepping onto a zebra: only on its junction's walk phase.
                    jid = lane[1:].rsplit("_", 2)[0]
                    links = api.trafficlight.getControlledLinks(jid)
                    state = api.trafficlight.getRedYellowGreenState(jid)
                    own = [i for i, g in enumerate(links) if g and g[0][1] == lane]
                    assert all(state[i] == "G" for i in own)
                    crossings_entered += 1
                prev[pid] = lane
        # SUMO's speeds, one per SUMO step (actors() holds them between steps).
        v = np.array(speeds)[steps]
        assert v.max() <= 1.8 + 1e-9
        # Moving at 1.0-1.8 m/s, except in the step where one stops or sets off.
        slow = np.argwhere((v > 1e-3) & (v < 1.0))
        for t, p in slow:
            assert min(v[max(t - 1, 0), p], v[min(t + 1, len(v) - 1), p]) < 1e-3
        assert len(slow) < 0.005 * (v > 1e-3).sum()
        assert crossings_entered > 0
        end = tr.actors()
        moved = np.hypot(end.x - start.x, end.y - start.y)
        assert (moved > 5.0).mean() > 0.8


def test_jaywalkers_cross_mid_block_and_cars_stop(town01, cache):
    cfg = TrafficConfig(cars=24, jaywalkers=3, jaywalk_every_s=(4.0, 8.0))
    with Traffic.create(town01, cfg, seed=5, cache=cache) as tr:
        crossed, waited = 0, 0
        for _ in range(60 * 30):
            before = [w.side for w in tr._jay.walkers]
            tr.step()
            crossed += sum(w.side != b for w, b in zip(tr._jay.walkers, before, strict=True))
            a = tr.actors()
            for k, w in enumerate(tr._jay.walkers):
                if not w.crossing:
                    continue
                assert 10.0 < w.s < w.piece.length - 10.0  # mid-block, off the zebras
                row = cfg.cars + cfg.parked_cars + cfg.pedestrians + k
                d = np.hypot(a.x[:cfg.cars] - a.x[row], a.y[:cfg.cars] - a.y[row])
                # SUMO's cars stop for a walker on the road, short of running it over.
                assert (d > a.length[:cfg.cars] / 2 + 1.0).all()
                waited += int(((d < 12.0) & (a.speed[:cfg.cars] < 0.1)).sum())
        assert crossed >= 3 and waited > 0


def test_one_libsumo_at_a_time_and_traci_alongside(town02, cache):
    cfg = TrafficConfig(cars=3, pedestrians=3, lights=True)
    with Traffic.create(town02, cfg, seed=1, cache=cache) as a:
        with pytest.raises(RuntimeError, match="one simulation per process"):
            Traffic.create(town02, cfg, seed=1, cache=cache)
        with Traffic.create(town02, cfg, seed=1, cache=cache, backend="traci") as b:
            for _ in range(60):
                a.step()
                b.step()
            assert np.array_equal(a.actors().x, b.actors().x)
    with pytest.raises(RuntimeError, match="closed"):
        a.step()
