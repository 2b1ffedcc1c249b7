"""`Traffic`: the SUMO simulation of a town's lights, cars, parked cars and pedestrians
(the package's docstring, `whydrive.world.traffic`, says how it runs)."""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import statistics
import sys
import time
from dataclasses import replace
from itertools import chain
from pathlib import Path

import numpy as np

from whydrive.world.geometry import Straight
from whydrive.world.pedestrians import JaywalkerSet
from whydrive.world.sumo_net import (
    DRIVING_LANE,
    SIDEWALK_LANE,
    SUMO_DT,
    TICKS_PER_SUMO_STEP,
    Crossing,
    LaneIndex,
    SumoNet,
    curb_strip,
    light_props,
    road_chains,
    sumo_binary,
    sumo_home,
)
from whydrive.world.town import Town
from whydrive.world.traffic.actors import (
    ACTOR_DTYPE,
    CAR,
    CAR_BODIES,
    EGO_LENGTH_M,
    EGO_WIDTH_M,
    N_COLOURS,
    PARKED_CAR,
    PEDESTRIAN,
    PEDESTRIAN_LENGTH_M,
    PEDESTRIAN_WIDTH_M,
    Actors,
)
from whydrive.world.traffic.config import TrafficConfig
from whydrive.world.traffic.lights import Light, actuated_phases, far_signal_position

DT = 1.0 / 30.0
"""whydrive's physics tick (s): every `TICKS_PER_SUMO_STEP`-th `Traffic.step` steps SUMO."""

_PED_LOOK_S = 0.6
_PED_CLEAR_M = 0.5  # the pedestrian's half width and a margin
_EGO_MATCH_M = 10.0  # SUMO's lane search around the ego: small, since it is most of the cost
_TOPUP_STEPS = 5  # routes and walks are extended once a second, long before they run out
_WALK_EDGES = 40


_LIBSUMO_OPEN: list[Traffic] = []


class Traffic:
    """Actors in a town, stepped once per 30 Hz tick. Build with `Traffic.create`."""

    def __init__(self, town: Town, cfg: TrafficConfig, seed: int) -> None:
        self.town = town
        self.cfg = cfg
        self.seed = seed
        self.net: SumoNet | None = None
        self.tick = 0
        self._sumo_steps = 0  # SUMO's state is of tick _sumo_steps * TICKS_PER_SUMO_STEP
        self._api = None
        # Filled while setting up, then split into constants and per-tick columns.
        self._actors = np.zeros(cfg.n_actors, dtype=ACTOR_DTYPE)
        self._actors["id"] = np.arange(cfg.n_actors)
        self._car_ids: list[str] = []
        self._ped_ids: list[str] = []
        self._ped_speed: list[float] = []
        self._ped_held: set[int] = set()
        self._jay: JaywalkerSet | list = []
        self._lights: tuple[Light, ...] = ()
        self._lights_step = -1
        self._light_of_lane: dict[LaneIndex, int] = {}
        self._ego = False
        self._ego_route = False
        self._ego_serial = 0
        self._ego_id = ""
        self._closed = False

    # ---- construction ---------------------------------------------------------------------

    @classmethod
    def create(cls, town: Town, cfg: TrafficConfig | str = "none", seed: int = 0, *,
               backend: str = "libsumo", keep_clear: tuple[float, float, float] | None = None,
               cache: Path | None = None) -> Traffic:
        """Traffic for `town` by `cfg` (a TrafficConfig or a preset name) and `seed`.

        `keep_clear` (x, y, radius): no car is placed within radius metres of (x, y), e.g.
        where the ego starts. `backend`: 'libsumo' (fast, one per process) or 'traci'.
        """
        if isinstance(cfg, str):
            cfg = TrafficConfig.preset(cfg)
        if backend not in ("libsumo", "traci"):
            raise ValueError(f"traffic backend {backend!r}: expected 'libsumo' or 'traci'")
        self = cls(town, cfg, seed)
        ss = np.random.SeedSequence(seed)
        rng_tls, rng_cars, rng_parked, rng_peds, rng_jay = (
            np.random.default_rng(s) for s in ss.spawn(5))
        self._keep_clear = keep_clear
        self._place_parked(rng_parked)
        if not cfg.needs_sumo:
            # Parked cars alone need no SUMO: nothing ever moves.
            self._freeze_layout()
            return self
        props = light_props(town) if cfg.lights else []
        self.net = SumoNet.build(town, frozenset(p.junction for p in props), cache=cache)
        self._start(backend, seed)
        try:
            self._add_types()
            self._setup_lights(rng_tls, props)
            self._rng_cars = rng_cars
            self._add_cars(rng_cars)
            self._rng_peds = rng_peds
            self._add_pedestrians(rng_peds)
            # Jaywalkers walk where SUMO's pedestrians do: mid-way along its sidewalk lane.
            strip = curb_strip(town)
            self._jay = JaywalkerSet(town, cfg.jaywalkers, rng_jay, cfg.pedestrian_speed,
                                     cfg.jaywalk_every_s, DT, town.lane_width + strip
                                     + (town.sidewalk_width - strip) / 2)
            self._jay_obstacles: dict[int, list[str]] = {}
            self._jay_serial = 0
            self._edge_routes: set[str] = set()
            self._freeze_layout()
            # One step, so that every actor is on the road when create returns.
            self._api.simulationStep()
            self._sumo_steps = 1
            self.tick = TICKS_PER_SUMO_STEP
        except BaseException:
            self.close()
            raise
        return self

    def _start(self, backend: str, seed: int) -> None:
        sumo_home()
        cmd = [sumo_binary("sumo"), "-n", str(self.net.path), "--step-length", f"{SUMO_DT}",
               "--seed", str(seed % 2_147_483_647), "--no-step-log", "true",
               "--no-warnings", "true", "--duration-log.disable", "true",
               "--collision.action", "none", "--time-to-teleport", "-1",
               "--pedestrian.model", "striping", "--xml-validation", "never",
               "--default.speeddev", "0.1",
               # Two stripes on the 0.8 m where pedestrians walk, so that they can pass.
               "--pedestrian.striping.stripe-width", "0.4",
               # No random slow-downs: each person walks at the speed drawn for them.
               "--pedestrian.striping.dawdling", "0"]
        if backend == "libsumo":
            if _LIBSUMO_OPEN:
                raise RuntimeError("libsumo runs one simulation per process and one Traffic "
                                   "is open: close it first, or create this one with "
                                   "backend='traci'")
            libsumo = _import_libsumo()
            libsumo.start(cmd)
            self._api = libsumo
            self._api_error = libsumo.TraCIException
            _LIBSUMO_OPEN.append(self)
        else:
            import traci

            label = f"whydrive-{id(self)}"
            traci.start(cmd, label=label)
            self._api = traci.getConnection(label)
            self._api_error = traci.TraCIException
        self._backend = backend

    def _add_types(self) -> None:
        vt = self._api.vehicletype
        for k, (length, width) in enumerate(CAR_BODIES):
            vt.copy("DEFAULT_VEHTYPE", f"car{k}")
            vt.setLength(f"car{k}", length)
            vt.setWidth(f"car{k}", width)
            vt.setImperfection(f"car{k}", 0.0)  # no dawdling: smooth at 30 Hz
            # Speed factors (1 +- 0.1) make some drivers slower, none faster than the limit.
            vt.setMaxSpeed(f"car{k}", self.town.speed_limit)
        vt.copy("DEFAULT_VEHTYPE", "ego")
        vt.setLength("ego", EGO_LENGTH_M)
        vt.setWidth("ego", EGO_WIDTH_M)
        vt.copy("DEFAULT_VEHTYPE", "obstacle")
        vt.setLength("obstacle", 1.0)
        vt.setWidth("obstacle", 1.0)
        vt.setMinGap("obstacle", 0.0)
        vt.copy("DEFAULT_PEDTYPE", "ped")
        vt.setLength("ped", PEDESTRIAN_LENGTH_M)
        vt.setWidth("ped", PEDESTRIAN_WIDTH_M)
        # A person walks at min(their speed, desiredMaxSpeed (1.39 m/s) x speedFactor):
        # lift the second above 1.8 m/s so that the speed drawn for each person holds.
        vt.setSpeedFactor("ped", 1.5)
        vt.setSpeedDeviation("ped", 0.0)

    # ---- lights ---------------------------------------------------------------------------

    def _setup_lights(self, rng: np.random.Generator, props) -> None:
        """Each signalised junction: one approach green at a time, then a walk phase."""
        cfg, api, net = self.cfg, self._api, self.net
        prop_at = {(p.junction, p.road): p for p in props}
        lights: list[Light] = []
        self._light_links: list[tuple[str, tuple[int, ...]]] = []
        self.cycles: dict[str, float] = {}
        self._walk_phase: dict[str, int] = {}  # actuated: the walk phase's index
        self._walk_skipped: set[str] = set()
        self.offsets: dict[str, float] = {}
        for jid in (j.id for j in self.town.junctions if j.id in net.signalised):
            links = api.trafficlight.getControlledLinks(jid)
            approaches = [a for a in net.approaches if a.junction == jid]
            edge_links: dict[str, list[int]] = {}
            crossing_links = []
            for i, group in enumerate(links):
                inc = group[0][0] if group else ""
                if inc.startswith(":"):
                    crossing_links.append(i)
                else:
                    edge_links.setdefault(inc.rsplit("_", 1)[0], []).append(i)
            n = len(links)
            phases = []

            def state(green: tuple[int, ...] = (), ch: str = "G", n=n) -> str:
                s = ["r"] * n
                for i in green:
                    s[i] = ch
                return "".join(s)

            for a in approaches:
                idx = tuple(edge_links.get(a.edge, ()))
                phases.append((float(rng.uniform(*cfg.green_s)), state(idx, "G")))
                phases.append((cfg.yellow_s, state(idx, "y")))
                phases.append((cfg.all_red_s, state()))
                self._light_links.append((jid, idx))
                p = prop_at.get((jid, a.road))
                if p is None:
                    # No pole: stand the light on the right curb at the stop line.
                    h = a.heading
                    pos = (a.stop_line[0] + math.sin(h) * self.town.lane_width / 2,
                           a.stop_line[1] - math.cos(h) * self.town.lane_width / 2)
                else:
                    pos = (p.x, p.y)
                far = None
                if cfg.far_signals:
                    road_on = any(abs(math.remainder(b.heading - a.heading - math.pi,
                                                     2 * math.pi)) < 0.3 for b in approaches)
                    far = far_signal_position(self.town.junction_by_id[jid].center,
                                              a.stop_line, a.heading, pos, road_on,
                                              self.town.lane_width)
                lights.append(Light(jid, a.lane, (float(pos[0]), float(pos[1])),
                                    -1 if p is None else p.prop, a.stop_line, a.heading, "r",
                                    far))
                self._light_of_lane[a.lane] = len(lights) - 1
                for c in a.connectors:
                    self._light_of_lane.setdefault(c, len(lights) - 1)
            if crossing_links:
                phases[-1] = (cfg.walk_all_red_s, phases[-1][1])
                phases.append((float(rng.uniform(*cfg.walk_s)), state(tuple(crossing_links))))
                phases.append((cfg.walk_clear_s, state()))
            fixed, n_approaches = phases, len(approaches)
            cycle = sum(d for d, _ in phases)
            offset = float(rng.uniform(0.0, cycle))
            self.cycles[jid], self.offsets[jid] = cycle, offset
            if cfg.signals == "actuated":
                # Same draws as fixed signals (so a seed's other traffic is the same either
                # way); the greens' drawn lengths become their maxDur.
                phases = actuated_phases(phases, cfg, bool(crossing_links))
                logic = self._logic(phases, actuated=True)
            else:
                logic = self._logic(phases)
            api.trafficlight.setProgramLogic(jid, logic)
            # Start `offset` seconds into the (fixed) cycle; actuated, in that slot's green
            # for the rest of the slot.
            t, k = offset, 0
            while t >= fixed[k][0]:
                t -= fixed[k][0]
                k += 1
            left = fixed[k][0] - t
            if cfg.signals == "actuated":
                k = k // 3 if k < 3 * n_approaches else n_approaches
                left = max(left, 1.0)
                if crossing_links:
                    self._walk_phase[jid] = n_approaches
            api.trafficlight.setPhase(jid, k)
            api.trafficlight.setPhaseDuration(jid, left)
        self._lights = tuple(lights)
        self._tls_ids = tuple(dict.fromkeys(j for j, _ in self._light_links))
        self._lights_of = {j: [k for k, (jj, _) in enumerate(self._light_links) if jj == j]
                           for j in self._tls_ids}
        self._tls_next = dict.fromkeys(self._tls_ids, -1.0)
        self._tls_due = -1.0

    def _logic(self, phases: list[tuple], actuated: bool = False):
        """A SUMO program from (duration, state) or, actuated, (duration, state, minDur,
        maxDur, next phases) rows."""
        rows = [p if len(p) == 5 else (p[0], p[1], p[0], p[0], ()) for p in phases]
        kind = 3 if actuated else 0  # SUMO's TrafficLightType: STATIC 0, ACTUATED 3
        if self._backend == "libsumo":
            libsumo = _import_libsumo()
            ph = [libsumo.TraCIPhase(d, s, mn, mx, tuple(nx)) for d, s, mn, mx, nx in rows]
            return libsumo.TraCILogic("whydrive", kind, 0, ph)
        import traci

        ph = [traci.trafficlight.Phase(d, s, mn, mx, tuple(nx)) for d, s, mn, mx, nx in rows]
        return traci.trafficlight.Logic("whydrive", kind, 0, ph)

    def lights(self) -> tuple[Light, ...]:
        """Every light of the town with its state now (one of LIGHT_STATES; empty without
        lights)."""
        # Lights switch only as SUMO steps.
        if not self._lights or self._lights_step == self._sumo_steps:
            return self._lights
        self._lights_step = self._sumo_steps
        # States only change at a phase switch, and SUMO says when the next one is due.
        now = self._sumo_steps * SUMO_DT + 1e-6
        if now < self._tls_due:
            return self._lights
        tl = self._api.trafficlight
        lights = list(self._lights)
        for jid in self._tls_ids:
            if now < self._tls_next[jid]:
                continue
            walk = self._walk_phase.get(jid)
            if walk is not None:
                phase = tl.getPhase(jid)
                if phase == walk and not self._walk_wanted(jid):
                    # SUMO's pedestrian push-button (its TraCIPedCrossing tutorial): nobody
                    # waits to cross, so the walk phase ends now, and with nobody on a
                    # crossing its clearance too (next tick).
                    tl.setPhaseDuration(jid, 0.0)
                    self._tls_next[jid] = now
                    self._walk_skipped.add(jid)
                    continue
                if jid in self._walk_skipped:
                    self._walk_skipped.discard(jid)
                    if phase > walk:
                        tl.setPhaseDuration(jid, 0.0)
                        self._tls_next[jid] = now
                        continue
            state = tl.getRedYellowGreenState(jid)
            self._tls_next[jid] = tl.getNextSwitch(jid)
            for k in self._lights_of[jid]:
                chars = {state[i] for i in self._light_links[k][1]}
                st = "G" if chars & {"G", "g"} else "y" if chars & {"y", "Y"} else "r"
                if lights[k].state != st:
                    lights[k] = replace(lights[k], state=st)
        self._tls_due = min(self._tls_next.values())
        self._lights = tuple(lights)
        return self._lights

    def _walk_wanted(self, jid: str) -> bool:
        """Whether someone stands at one of the junction's crossings, about to use it (on
        its walking area with a crossing next), or is on a crossing."""
        person = self._api.person
        walking_area, crossing = f":{jid}_w", f":{jid}_c"
        for pid in self._ped_ids:
            road = person.getRoadID(pid)
            if road.startswith(crossing):
                return True
            if road.startswith(walking_area) and person.getNextEdge(pid).startswith(crossing):
                return True
        return False

    def light_for_lane(self, lane: LaneIndex) -> Light | None:
        """The light controlling `lane`: its approach's, for the approach lane and for the
        junction connectors leaving it; None for any other lane."""
        k = self._light_of_lane.get(tuple(lane))
        return None if k is None else self.lights()[k]

    @property
    def crossings(self) -> tuple[Crossing, ...]:
        """The zebra crossings (centre line, width) of SUMO's network; empty without SUMO."""
        return self.net.crossings if self.net is not None else ()

    # ---- cars -----------------------------------------------------------------------------

    def _edge_point(self, edge: str, pos: float) -> tuple[float, float]:
        lane = f"{edge}_{DRIVING_LANE}"
        shape = self.net.lane_shapes[lane]
        g = pos * self.net.geometry_factor[lane]
        seg = np.sqrt((np.diff(shape, axis=0) ** 2).sum(1))
        s = np.concatenate([[0.0], np.cumsum(seg)])
        return float(np.interp(g, s, shape[:, 0])), float(np.interp(g, s, shape[:, 1]))

    def _clear(self, x: float, y: float) -> bool:
        kc = self._keep_clear
        return kc is None or math.hypot(x - kc[0], y - kc[1]) > kc[2]

    def _walk(self, rng: np.random.Generator, start: str, n: int) -> list[str]:
        out = [start]
        for _ in range(n):
            nxt = self.net.successors.get(out[-1])
            if not nxt:
                break
            out.append(nxt[int(rng.integers(len(nxt)))])
        return out

    def _add_cars(self, rng: np.random.Generator) -> None:
        cfg, api, net = self.cfg, self._api, self.net
        edges = list(net.road_edges)
        lengths = np.array([net.lane_lengths[f"{e}_{DRIVING_LANE}"] for e in edges])
        placed: list[tuple[str, float]] = []
        self._car_ids: list[str] = []
        a = self._actors
        for slot in range(cfg.cars):
            for _ in range(500):
                k = int(rng.choice(len(edges), p=lengths / lengths.sum()))
                pos = float(rng.uniform(2.0, max(lengths[k] - 2.0, 2.5)))
                if any(e == edges[k] and abs(p - pos) < 12.0 for e, p in placed):
                    continue
                if self._clear(*self._edge_point(edges[k], pos)):
                    break
            else:
                raise ValueError(f"town {self.town.name!r} has no room for {cfg.cars} cars: "
                                 f"expected fewer cars, or a smaller keep_clear radius")
            placed.append((edges[k], pos))
            body = int(rng.integers(len(CAR_BODIES)))
            vid = f"car{slot}"
            route = self._walk(rng, edges[k], _WALK_EDGES)
            api.route.add(f"{vid}.r0", route)
            api.vehicle.add(vid, f"{vid}.r0", typeID=f"car{body}", depart="now",
                            departLane=str(DRIVING_LANE), departPos=f"{pos:.3f}",
                            departSpeed="0")
            self._car_ids.append(vid)
            a[slot]["kind"] = CAR
            a[slot]["length"], a[slot]["width"] = CAR_BODIES[body]
            a[slot]["colour"] = int(rng.integers(N_COLOURS))

    def _topup(self) -> None:
        """Extend routes and walks that near their end, so that nobody ever arrives."""
        api = self._api
        for vid in self._car_ids:
            i = api.vehicle.getRouteIndex(vid)
            # SUMO's own route, not a count kept here: a caller may have set another.
            route = api.vehicle.getRoute(vid)
            if i >= 0 and len(route) - i < 6:
                ahead = list(route[i:])
                new = ahead + self._walk(self._rng_cars, ahead[-1], _WALK_EDGES)[1:]
                api.vehicle.setRoute(vid, new)
        for slot, pid in enumerate(self._ped_ids):
            if api.person.getRemainingStages(pid) <= 1:
                self._append_walk(slot)

    # ---- parked cars ----------------------------------------------------------------------

    def _place_parked(self, rng: np.random.Generator) -> None:
        cfg, town = self.cfg, self.town
        if not cfg.parked_cars:
            return
        margin = 12.0  # past the light, the speed sign and the zebra of the junction ahead
        spots = []  # (lane, s_from, s_to)
        for lanes in road_chains(town).values():
            total = sum(ln.length for ln in lanes)
            s0 = 0.0
            for ln in lanes:
                if isinstance(ln.piece, Straight):
                    lo = max(1.0, margin - s0) + 3.0
                    hi = min(ln.length - 1.0, total - margin - s0) - 3.0
                    if hi > lo:
                        spots.append((ln, lo, hi))
                s0 += ln.length
        if not spots:
            raise ValueError(f"town {town.name!r} has no straight curb for parked cars")
        w = np.array([hi - lo for _, lo, hi in spots])
        props = [(p.x, p.y, p.yaw, p.length, p.width) for p in town.props]
        placed: list[tuple[float, float, float, float, float]] = []
        base = cfg.cars
        a = self._actors
        # Only bodies whose curb-side flank stays on the curb strip, off the walkway.
        room = town.lane_width / 2 + curb_strip(town) - cfg.parked_inset_m
        bodies = [b for b in CAR_BODIES if b[1] <= room + 1e-9]
        if not bodies:
            raise ValueError(f"TrafficConfig.parked_inset_m is {cfg.parked_inset_m}, which "
                             f"leaves {room:.2f} m of curb strip in town {town.name!r}: "
                             f"expected room for a {min(b[1] for b in CAR_BODIES)} m wide car")
        for n in range(cfg.parked_cars):
            length, width = bodies[int(rng.integers(len(bodies)))]
            for _ in range(500):
                ln, lo, hi = spots[int(rng.choice(len(spots), p=w / w.sum()))]
                s = float(rng.uniform(lo, hi))
                x, y = ln.piece.point_at(s, -(cfg.parked_inset_m + width / 2))
                box = (x, y, ln.piece.heading_at(s), length, width)
                if not self._clear(x, y):
                    continue
                if any(_boxes_overlap(box, q, 0.5) for q in placed):
                    continue
                if any(abs(q[0] - x) + abs(q[1] - y) < 20 and _boxes_overlap(box, q, 0.3)
                       for q in props):
                    continue
                break
            else:
                raise ValueError(f"town {town.name!r} has no room for {cfg.parked_cars} parked "
                                 f"cars: expected fewer")
            placed.append(box)
            r = a[base + n]
            r["kind"], r["active"] = PARKED_CAR, True
            r["x"], r["y"], r["yaw"], r["speed"] = x, y, box[2], 0.0
            r["length"], r["width"] = length, width
            r["colour"] = int(rng.integers(N_COLOURS))

    # ---- pedestrians ----------------------------------------------------------------------

    def _add_pedestrians(self, rng: np.random.Generator) -> None:
        cfg, api, net = self.cfg, self._api, self.net
        self._ped_ids: list[str] = []
        self._ped_speed: list[float] = []
        self._ped_held: set[int] = set()
        self._ped_dest: list[tuple[str, float]] = []
        base = self._ped_base = cfg.cars + cfg.parked_cars
        a = self._actors
        edges = list(net.road_edges)
        for n in range(cfg.pedestrians):
            e = edges[int(rng.integers(len(edges)))]
            length = net.lane_lengths[f"{e}_{SIDEWALK_LANE}"]
            pos = float(rng.uniform(1.0, max(length - 1.0, 1.5)))
            pid = f"ped{n}"
            api.person.add(pid, e, pos, typeID="ped")
            speed = float(rng.uniform(*cfg.pedestrian_speed))
            api.person.setSpeed(pid, speed)
            self._ped_speed.append(speed)
            self._ped_ids.append(pid)
            self._ped_dest.append((e, pos))
            self._append_walk(n)
            self._append_walk(n)
            r = a[base + n]
            r["kind"] = PEDESTRIAN
            r["length"], r["width"] = PEDESTRIAN_LENGTH_M, PEDESTRIAN_WIDTH_M
            r["colour"] = int(rng.integers(N_COLOURS))
        for n in range(cfg.jaywalkers):
            r = a[base + cfg.pedestrians + n]
            r["kind"], r["active"] = PEDESTRIAN, True
            r["length"], r["width"] = PEDESTRIAN_LENGTH_M, PEDESTRIAN_WIDTH_M
            r["colour"] = int(rng.integers(N_COLOURS))

    def _append_walk(self, slot: int) -> None:
        """Add a walk from where the person's plan ends to a random sidewalk spot."""
        api, net, rng = self._api, self.net, self._rng_peds
        edges = net.road_edges
        frm, frm_pos = self._ped_dest[slot]
        for _ in range(20):
            to = edges[int(rng.integers(len(edges)))]
            if to == frm:
                continue
            pos = float(rng.uniform(1.0, max(net.lane_lengths[f"{to}_{SIDEWALK_LANE}"] - 1.0,
                                             1.5)))
            stages = api.simulation.findIntermodalRoute(frm, to, departPos=frm_pos,
                                                        arrivalPos=pos, pType="ped")
            if stages and all(s.edges for s in stages):
                for st in stages:
                    api.person.appendStage(self._ped_ids[slot], st)
                self._ped_dest[slot] = (to, pos)
                return
        raise RuntimeError(f"town {self.town.name!r}: SUMO finds no walk from {frm}")

    # ---- jaywalkers -----------------------------------------------------------------------

    def _hold_pedestrians(self, x: float, y: float, yaw: float) -> None:
        """SUMO's pedestrians do not see the ego (it is moved, not driven, so their model
        does not reckon with it where their walking areas meet the road): one about to walk
        into its side or back within `_PED_LOOK_S` stands still until the way is clear. One
        ahead of its front bumper walks on, since the ego waits for them."""
        # The poses read last tick (the env reads them every tick) do: 33 ms stale against a
        # 0.6 s look-ahead. Read now only when nobody has.
        a = self._last if self._actors_tick >= self.tick - 1 else self.actors()
        base, n = self._ped_base, len(self._ped_ids)
        px, py = a.x[base:base + n], a.y[base:base + n]
        near = (np.abs(px - x) + np.abs(py - y) < 8.0).nonzero()[0].tolist()
        hold = set()
        c, s = math.cos(yaw), math.sin(yaw)
        hl, hw = EGO_LENGTH_M / 2 + _PED_CLEAR_M, EGO_WIDTH_M / 2 + _PED_CLEAR_M
        for k in near:
            # At the speed they walk, not the speed they have: one held here stands still,
            # and let go would walk a SUMO step (0.3 m) into the car before the next look.
            v, h = self._ped_speed[k], a.yaw.item(base + k)
            fx = px.item(k) + v * _PED_LOOK_S * math.cos(h) - x
            fy = py.item(k) + v * _PED_LOOK_S * math.sin(h) - y
            along, across = fx * c + fy * s, -fx * s + fy * c
            nx, ny = px.item(k) - x, py.item(k) - y
            ahead = nx * c + ny * s > EGO_LENGTH_M / 2
            if abs(along) < hl and abs(across) < hw and not ahead:
                hold.add(k)
        person = self._api.person
        for k in hold - self._ped_held:
            person.setSpeed(self._ped_ids[k], 0.0)
        for k in self._ped_held - hold:
            person.setSpeed(self._ped_ids[k], self._ped_speed[k])
        self._ped_held = hold

    def _step_jaywalkers(self) -> None:
        jay, api = self._jay, self._api
        for k in jay.wants_to_cross(self.tick):
            if self._road_busy(k):
                jay.postpone(k, self.tick)
            else:
                jay.start_crossing(k)
                self._add_obstacles(k)
        for k in jay.step(self.tick):
            for oid in self._jay_obstacles.pop(k, []):
                api.vehicle.remove(oid)

    def _crossing_point(self, k: int) -> tuple[float, float, float, str, int]:
        """Road centre point, heading, road and piece index where jaywalker k crosses."""
        w = self._jay.walkers[k]
        x, y = w.piece.point_at(w.s)
        return x, y, w.piece.heading_at(w.s), w.road, w.index

    def _road_busy(self, k: int) -> bool:
        """Whether a car (the ego included) is within the gap of where k would cross."""
        x, y, h, _, _ = self._crossing_point(k)
        act = self.actors()
        cars = (act.kind == CAR) & act.active
        d = np.hypot(act.x[cars] - x, act.y[cars] - y)
        if (d < self._jay.gap_m).any():
            return True
        if self._ego:
            ex, ey = self._ego_pose
            if math.hypot(ex - x, ey - y) < self._jay.gap_m:
                return True
        # Nor does anyone step out through a parked car.
        parked = act.kind == PARKED_CAR
        along = np.abs((act.x[parked] - x) * math.cos(h) + (act.y[parked] - y) * math.sin(h))
        side = np.abs(-(act.x[parked] - x) * math.sin(h) + (act.y[parked] - y) * math.cos(h))
        return bool(((along < act.length[parked] / 2 + 0.8) & (side < 8.0)).any())

    def _add_obstacles(self, k: int) -> None:
        api, net = self._api, self.net
        x, y, h, rid, _ = self._crossing_point(k)
        half = self.town.lane_width / 2
        obstacles = []
        for fwd in (True, False):
            edge = net.edge_near(rid, fwd, x, y)
            # The obstacle's front is on the walker's line, at the lane's centre.
            # The forward lane lies right of the road's direction, the backward one left.
            sign = 1.0 if fwd else -1.0
            hh = h if fwd else h + math.pi
            px, py = x + sign * half * math.sin(h), y - sign * half * math.cos(h)
            self._jay_serial += 1
            oid = f"jw{k}.{self._jay_serial}"
            rid_route = f"edge:{edge}"
            if rid_route not in self._edge_routes:
                api.route.add(rid_route, [edge])
                self._edge_routes.add(rid_route)
            api.vehicle.add(oid, rid_route, typeID="obstacle", depart="now",
                            departLane=str(DRIVING_LANE), departSpeed="0")
            api.vehicle.setSpeedMode(oid, 0)
            api.vehicle.setSpeed(oid, 0.0)
            fx, fy = px + 0.5 * math.cos(hh), py + 0.5 * math.sin(hh)
            # Placed once: with speed 0 and no safety checks, it stays until removed.
            api.vehicle.moveToXY(oid, edge, DRIVING_LANE, fx, fy, keepRoute=1)
            obstacles.append(oid)
        self._jay_obstacles[k] = obstacles

    # ---- stepping -------------------------------------------------------------------------

    def step(self, ego_x: float | None = None, ego_y: float | None = None,
             ego_yaw: float = 0.0, ego_speed: float = 0.0) -> None:
        """Advance one 30 Hz tick, with the ego car (centre, yaw, speed) where whydrive has
        it: SUMO's cars follow it, wait for it and stop behind it. Off the road, SUMO holds
        it off its network, where nobody meets it; with ego_x None, SUMO has no ego. The ego
        is not among `actors()`. SUMO itself steps, with the ego where this tick puts it, on
        every `TICKS_PER_SUMO_STEP`-th tick (see the module)."""
        if self._api is None:
            if self._closed:
                raise RuntimeError("this Traffic is closed")
            return
        api = self._api
        sync = (self.tick + 1) % TICKS_PER_SUMO_STEP == 0
        if ego_x is not None:
            self._ego_pose = (ego_x, ego_y)  # every tick: the jaywalkers look at it
        if sync:
            self._place_ego(ego_x, ego_y, ego_yaw, ego_speed)
            if self._ego and self._ped_ids:
                self._hold_pedestrians(ego_x, ego_y, ego_yaw)
        if len(self._jay):
            self._step_jaywalkers()
        self.tick += 1
        if not sync:
            return
        api.simulationStep()
        self._sumo_steps += 1
        if self._walk_phase and self._sumo_steps * SUMO_DT + 1e-6 >= self._tls_due:
            # The push-buttons work whether or not anyone reads the lights.
            self.lights()
        if self._sumo_steps % _TOPUP_STEPS == 0:
            self._topup()

    def _place_ego(self, ego_x: float | None, ego_y: float | None, ego_yaw: float,
                   ego_speed: float) -> None:
        """SUMO's copy of the ego to whydrive's pose (added or removed as needed)."""
        api = self._api
        if ego_x is not None:
            c, s = math.cos(ego_yaw), math.sin(ego_yaw)
            fx, fy = ego_x + c * EGO_LENGTH_M / 2, ego_y + s * EGO_LENGTH_M / 2
            if not self._ego:
                if not self._ego_route:
                    api.route.add("ego.r", [self.net.road_edges[0]])
                    self._ego_route = True
                self._ego_serial += 1
                self._ego_id = f"ego.{self._ego_serial}"  # a removed id may linger a step
                api.vehicle.add(self._ego_id, "ego.r", typeID="ego", depart="now")
                api.vehicle.setSpeedMode(self._ego_id, 0)
                self._ego = True
            try:
                # A small search radius: SUMO's lane search is most of this call's cost.
                api.vehicle.moveToXY(self._ego_id, "", 0, fx, fy,
                                     90.0 - math.degrees(ego_yaw), keepRoute=2,
                                     matchThreshold=_EGO_MATCH_M)
            except self._api_error:
                # SUMO found no place for it at all: out of SUMO until it is back, rather
                # than left to drive on by itself.
                api.vehicle.remove(self._ego_id)
                self._ego = False
            else:
                api.vehicle.setPreviousSpeed(self._ego_id, ego_speed)
        elif self._ego:
            api.vehicle.remove(self._ego_id)
            self._ego = False

    def actors(self) -> Actors:
        """Every actor now, in a fixed layout: cars, then parked cars, then pedestrians
        (SUMO's, then the jaywalkers). Its arrays are read-only and never change later."""
        if self._actors_tick == self.tick:
            return self._last
        if self._read_step != self._sumo_steps:
            self._read_sumo()
        out = self._cols_read.copy()
        since = self.tick - self._sumo_steps * TICKS_PER_SUMO_STEP
        if since:
            # Carried on from SUMO's last step at its speed and heading (the velocity is 0
            # in every row SUMO does not move).
            out[:2] += self._velocity * (since * DT)
        if len(self._jay):
            out[:, self._jay_rows] = np.array(self._jay.positions())
        out.flags.writeable = False
        st = self._static
        self._last = Actors(st["id"], st["kind"], self._active_read, out[0], out[1], out[2],
                            out[3], st["length"], st["width"], st["colour"])
        self._actors_tick = self.tick
        return self._last

    def _read_sumo(self) -> None:
        """Every SUMO actor's pose and speed after SUMO's last step."""
        vpos, vang, vspd, ppos, pang, pspd = self._getters
        cars, peds = self._car_ids, self._ped_ids
        rows = self._sumo_rows
        # One libsumo call per value and a dozen whole-array operations: per-row numpy
        # access would cost more than SUMO's own step.
        n = len(rows)
        pos = np.fromiter(chain.from_iterable(chain(map(vpos, cars), map(ppos, peds))),
                          np.float64, 2 * n).reshape(n, 2)
        yaw = np.radians(90.0 - np.fromiter(chain(map(vang, cars), map(pang, peds)),
                                            np.float64, n))
        yaw = np.remainder(yaw + np.pi, 2 * np.pi) - np.pi
        speed = np.fromiter(chain(map(vspd, cars), map(pspd, peds)), np.float64, n)
        out = self._cols0.copy()
        c, s = np.cos(yaw), np.sin(yaw)
        # SUMO places a vehicle by its front bumper, whydrive by its centre (a pedestrian's
        # half length is 0 here: SUMO already gives its centre).
        out[0, rows] = pos[:, 0] - self._half_length * c
        out[1, rows] = pos[:, 1] - self._half_length * s
        out[2, rows] = yaw
        out[3, rows] = speed
        active = self._active0
        on = pos[:, 0] > -1e6  # SUMO's invalid position: not on the road yet
        if not on.all():
            active = active.copy()
            active[rows] = on
            out[:, rows[~on]] = 0.0
            speed = out[3, rows]
            active.flags.writeable = False
        self._cols_read, self._active_read = out, active
        velocity = np.zeros((2, out.shape[1]))
        velocity[0, rows] = speed * c
        velocity[1, rows] = speed * s
        self._velocity = velocity
        self._read_step = self._sumo_steps

    def _freeze_layout(self) -> None:
        """Fix the per-actor constants and the parked cars once set-up is done."""
        a, cfg = self._actors, self.cfg
        self._static = {}
        for k in ("id", "kind", "length", "width", "colour"):
            self._static[k] = a[k].copy()
            self._static[k].flags.writeable = False
        p0 = cfg.cars + cfg.parked_cars
        self._sumo_rows = np.concatenate([np.arange(cfg.cars),
                                          np.arange(p0, p0 + cfg.pedestrians)])
        self._jay_rows = np.arange(p0 + cfg.pedestrians, cfg.n_actors)
        self._half_length = np.concatenate([a["length"][:cfg.cars] / 2,
                                            np.zeros(cfg.pedestrians)])
        self._cols0 = np.array([a["x"], a["y"], a["yaw"], a["speed"]])
        self._active0 = np.ones(cfg.n_actors, dtype=bool)
        self._active0.flags.writeable = False
        self._actors_tick = self._read_step = -1
        if self._api is None:
            self._getters = ()
            cols = self._cols0
            cols.flags.writeable = False
            st = self._static
            self._last = Actors(st["id"], st["kind"], self._active0, cols[0], cols[1],
                                cols[2], cols[3], st["length"], st["width"], st["colour"])
            self._actors_tick = self.tick
        elif self._backend == "libsumo":
            libsumo = _import_libsumo()
            # The SWIG functions themselves: libsumo's Python wrappers around them add a
            # fifth to every call, and actors() makes a hundred calls a tick.
            raw = getattr(libsumo, "_libsumo", None)
            names = ("vehicle_getPosition", "vehicle_getAngle", "vehicle_getSpeed",
                     "person_getPosition", "person_getAngle", "person_getSpeed")
            if raw is not None and all(hasattr(raw, n) for n in names):
                self._getters = tuple(getattr(raw, n) for n in names)
            else:
                v, p = libsumo.vehicle, libsumo.person
                self._getters = (v.getPosition, v.getAngle, v.getSpeed, p.getPosition,
                                 p.getAngle, p.getSpeed)
        else:
            v, p = self._api.vehicle, self._api.person
            self._getters = (v.getPosition, v.getAngle, v.getSpeed, p.getPosition, p.getAngle,
                             p.getSpeed)

    def lane_of(self, actor: int) -> tuple[LaneIndex, float] | None:
        """The whydrive lane a SUMO car is on and where its front bumper is along it (m), or
        None (not a moving car, or not on the road), as of SUMO's last step (`actors()`
        matches it on the ticks SUMO steps, `tick % TICKS_PER_SUMO_STEP == 0`)."""
        if self._api is None or not 0 <= actor < self.cfg.cars:
            return None
        veh = self._api.vehicle
        vid = self._car_ids[actor]
        lane = veh.getLaneID(vid)
        pos = veh.getLanePosition(vid)
        idx = self.net.whydrive_lane(lane, pos)
        if idx is None:
            return None
        # SUMO's lane positions are metres of the edge's length, stretched onto each lane's
        # shape: back to metres along the shapes, which follow whydrive's lane.
        geo = self.net.geometry_factor
        spans = self.net.spans[idx]
        length = self.town.network.get_lane(idx).length
        total = sum((sp.end - sp.start) * geo[sp.lane] for sp in spans)
        before = 0.0
        for sp in spans:
            if sp.lane == lane:
                s = (before + (pos - sp.start) * geo[lane]) * length / max(total, 1e-9)
                return idx, float(np.clip(s, 0.0, length))
            before += (sp.end - sp.start) * geo[sp.lane]
        return idx, 0.0

    # ---- closing --------------------------------------------------------------------------

    def close(self) -> None:
        """Stop SUMO (idempotent)."""
        if self._api is not None:
            try:
                self._api.close()
            finally:
                if self in _LIBSUMO_OPEN:
                    _LIBSUMO_OPEN.remove(self)
                self._api = None
        self._closed = True

    def __enter__(self) -> Traffic:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # at interpreter exit, libsumo may be gone already
            return


def _import_libsumo():
    """libsumo, imported without the notice it prints when the installed pyarrow differs
    from the one it was built with (it bundles its own Arrow library, so both coexist).
    Its own switch for that notice, LIBSUMO_AS_TRACI, would also turn traci into libsumo."""
    if "libsumo" not in sys.modules:
        with contextlib.redirect_stdout(io.StringIO()):
            import libsumo  # noqa: F401
    return sys.modules["libsumo"]


def _boxes_overlap(a, b, gap: float) -> bool:
    """Separating-axis test of two oriented boxes (x, y, yaw, length, width), grown by gap."""
    if math.hypot(a[0] - b[0], a[1] - b[1]) > (math.hypot(a[3], a[4])
                                               + math.hypot(b[3], b[4])) / 2 + gap:
        return False
    def corners(p):
        c, s = math.cos(p[2]), math.sin(p[2])
        hl, hw = p[3] / 2 + gap / 2, p[4] / 2 + gap / 2
        return np.array([[p[0] + c * u - s * v, p[1] + s * u + c * v]
                         for u, v in ((hl, hw), (hl, -hw), (-hl, -hw), (-hl, hw))])
    ca, cb = corners(a), corners(b)
    for yaw in (a[2], a[2] + math.pi / 2, b[2], b[2] + math.pi / 2):
        axis = np.array([math.cos(yaw), math.sin(yaw)])
        pa, pb = ca @ axis, cb @ axis
        if pa.max() < pb.min() or pb.max() < pa.min():
            return False
    return True


# ---- benchmark ----------------------------------------------------------------------------


def traffic_steps_per_s(town: str = "town01", preset: str = "busy", ticks: int = 3000,
                        runs: int = 5, seed: int = 0) -> dict:
    """Ticks per second of `Traffic.step` plus reading every pose and light (`actors()`,
    `lights()`), with an ego driving a route at 15 m/s; the median of `runs` runs.

    `steps_per_s` is wall-clock; `cpu_steps_per_s` counts this process's CPU time only,
    which is what the code costs when the machine's cores are shared with other work.
    """
    from whydrive.world.route import Route

    t = Town.named(town)
    route = Route.random(t, np.random.default_rng(seed), min_m=300.0)
    n = len(route.x)
    wall, cpu = [], []
    for r in range(runs):
        with Traffic.create(t, preset, seed + r) as traffic:
            t0, c0 = time.perf_counter(), time.process_time()
            for k in range(ticks):
                i = k % n
                traffic.step(route.x[i], route.y[i], route.heading[i], 15.0)
                traffic.actors()
                traffic.lights()
            wall.append(ticks / (time.perf_counter() - t0))
            cpu.append(ticks / max(time.process_time() - c0, 1e-9))
    return {"town": town, "preset": preset, "ticks": ticks, "runs": runs,
            "actors": TrafficConfig.preset(preset).n_actors,
            "steps_per_s": round(statistics.median(wall), 1),
            "cpu_steps_per_s": round(statistics.median(cpu), 1),
            "runs_steps_per_s": [round(v, 1) for v in wall],
            "load_average_1min": round(os.getloadavg()[0], 2)}


if __name__ == "__main__":
    print(json.dumps(traffic_steps_per_s()))
