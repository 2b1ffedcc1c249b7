"""What the traffic puts in the ego's path: hazard features, collisions and stop lines.

With `EnvConfig.traffic` other than "none", the env appends `N_HAZARD` values to the
paper's state (after the waypoints). Distances run along the route, from the ego's front
bumper to the hazard's near edge, and are divided by their range and capped at 1; every
group starts with a presence flag, and an absent group reads flag 0, distance 1 and zeros,
so that it says nothing:

  idx  name               meaning (scale)
   0   lead_present       a moving car (SUMO's) whose footprint reaches into the ego's path
                          ahead: the nearest one
   1   lead_gap           bumper-to-bumper gap / 50 m
   2   lead_rel_speed     its speed along the path minus the ego's / 15 m/s, in [-1, 1]
   3   light_present      a signalised stop line on the route within 100 m
   4   stop_line_dist     front bumper to the stop line / 100 m
   5   light_green        one-hot state of that stop line's light (all 0 when absent)
   6   light_yellow
   7   light_red
   8   ped_present        a pedestrian standing in the ego's path (or at its edge, where
                          the turning body reaches), not walking across it: the nearest
                          one (of a group within 1.5 m of it along the path, the one
                          furthest into the path)
   9   ped_dist           front bumper to the pedestrian / 50 m
  10   ped_lateral        its offset from the path's centre line / 5 m, left +, in [-1, 1]
  11   ped_lateral_speed  its speed across the path / 2 m/s, left +, in [-1, 1]
  12   parked_present     a parked car reaching into the ego's lane ahead or alongside: the
                          nearest one
  13   parked_dist        gap / 50 m (0 while alongside)
  14   parked_clearance   path centre line to its near flank / 2 m (1.15 m for every
                          parked car: a car keeping its lane passes with 0.15 m to spare)
  15   speed_limit        the speed limit / 15 m/s (always present)
  16   walker_present     a pedestrian walking across the path, or into it within 3 s
                          (faster than 0.2 m/s across it): the nearest one
  17   walker_dist        front bumper to them / 50 m
  18   walker_lateral     their offset from the path's centre line / 5 m, left +
  19   walker_lateral_speed  their speed across the path / 2 m/s, left +
  20   zebra_present      a zebra crossing on the path within 50 m that the car's body has
                          not yet cleared
  21   zebra_dist         front bumper to its near edge / 50 m (0 once the front is on it)
  22   zebra_far          front bumper to its far edge / 50 m (0 once the front is past it;
                          the body clears it 5 m later)

"The path" is the route's centre line; an actor is in it when its footprint comes within
the ego's body reach on its side + a margin of that line, measured across the line at the
actor's nearest route point, with the footprint turned by its heading relative to the
route (a car crossing the path is as long as it is across it). The body reaches 1 m
either side on a straight and more in turns (`body_sweep`): highway-env's car yaws off
its path by its slip angle, reaching 1.39 m to the inside and 1.93 m to the outside of an
8.25 m junction turn. Past the route's end the path runs straight on.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from whydrive.world.route import SAMPLE_M, Route
from whydrive.world.traffic import ACTOR_KINDS, CAR, PARKED_CAR, PEDESTRIAN, Traffic

HAZARD_FEATURES = ("lead_present", "lead_gap", "lead_rel_speed", "light_present",
                   "stop_line_dist", "light_green", "light_yellow", "light_red", "ped_present",
                   "ped_dist", "ped_lateral", "ped_lateral_speed", "parked_present",
                   "parked_dist", "parked_clearance", "speed_limit", "walker_present",
                   "walker_dist", "walker_lateral", "walker_lateral_speed", "zebra_present",
                   "zebra_dist", "zebra_far")
N_HAZARD = len(HAZARD_FEATURES)
HAZARD_LOW = np.array([0, 0, -1, 0, 0, 0, 0, 0, 0, 0, -1, -1, 0, 0, 0, 0, 0, 0, -1, -1, 0, 0, 0],
                      dtype=np.float32)
HAZARD_HIGH = np.ones(N_HAZARD, dtype=np.float32)
HAZARD_ABSENT = np.array([0, 1, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0, 1, 1],
                         dtype=np.float32)
"""The vector with nothing present (speed limit 0 here; the env always fills it in)."""

LEAD_RANGE_M = 50.0
LIGHT_RANGE_M = 100.0
PED_RANGE_M = 50.0
PARKED_RANGE_M = 50.0
SPEED_SCALE_MPS = 15.0
PED_LATERAL_SCALE_M = 5.0
PED_SPEED_SCALE_MPS = 2.0
CLEARANCE_SCALE_M = 2.0

EGO_HALF_LENGTH_M, EGO_HALF_WIDTH_M = 2.5, 1.0  # highway-env's 5 m x 2 m car
PEDESTRIAN_HALF_M = 0.25  # half of a pedestrian's 0.5 m footprint width
CAR_MARGIN_M = 0.3
"""A car within this of the ego's swept width is in its path (0.3 m: an oncoming car in
its own lane stays 1.5 m clear of it; a parked car's flank, 0.15 m)."""
PED_MARGIN_M = 0.6
PED_HORIZON_S = 3.0
"""A pedestrian walking towards the path counts once it would reach it within this."""
PED_GROUP_M = 1.5
WALKING_MPS = 0.2
"""Across the path faster than this, a pedestrian is walking (features 16-19), else standing
(features 8-11)."""
ZEBRA_RANGE_M = 50.0
_REACH_M = 60.0  # nothing farther than the ranges plus a car length matters
_NEAR_M = 8.5  # nor farther off the path than a pedestrian who reaches it within 3 s
_WINDOW_BACK = int(8.0 / SAMPLE_M)  # a parked car alongside
_WINDOW_AHEAD = int(58.0 / SAMPLE_M)
_COARSE = 2  # route samples every metre for the nearest-point search, refined after


@functools.lru_cache(maxsize=256)
def body_sweep(curvature: float) -> tuple[float, float]:
    """(left, right): how far the ego's body reaches either side of a path of this signed
    curvature (1/m, left positive) that its centre follows, measured across the path as
    the hazards are. highway-env's car moves at slip angle beta (sin beta = kappa L / 2)
    off its heading, so its body stands yawed by beta off the path: in an 8.25 m turn it
    reaches 1.39 m to the inside (its inner flank) and 1.93 m to the outside (its outer
    corners), against 1 m either side on a straight."""
    k = abs(curvature)
    if k < 1e-9:
        return EGO_HALF_WIDTH_M, EGO_HALF_WIDTH_M
    r = 1.0 / k
    b = math.asin(min(k * EGO_HALF_LENGTH_M, 1.0))
    cb, sb = math.cos(b), math.sin(b)
    # The body of a right turn, its centre at the origin heading +x, yawed out (left) by
    # beta; the turn's centre at (0, -r). Outermost: a corner; innermost: a side's point
    # nearest the turn's centre.
    hl, hw = EGO_HALF_LENGTH_M, EGO_HALF_WIDTH_M
    corners = [(u * cb - w * sb, u * sb + w * cb + r)
               for u, w in ((hl, hw), (hl, -hw), (-hl, -hw), (-hl, hw))]
    outer = max(math.hypot(x, y) for x, y in corners) - r
    near = math.inf
    for (ax, ay), (bx, by) in zip(corners, corners[1:] + corners[:1], strict=True):
        ex, ey = bx - ax, by - ay
        t = min(max(-(ax * ex + ay * ey) / (ex * ex + ey * ey), 0.0), 1.0)
        near = min(near, math.hypot(ax + t * ex, ay + t * ey))
    inner = r - near
    return (inner, outer) if curvature > 0 else (outer, inner)


@dataclass(frozen=True)
class StopLine:
    """A signalised stop line on the route: route distance `s` (m) and the index of its
    light in `Traffic.lights()`."""

    s: float
    light: int


def route_stop_lines(route: Route, traffic: Traffic) -> tuple[StopLine, ...]:
    """The stop lines where the route leaves an approach lane into a signalised junction."""
    lights = traffic.lights()
    by_lane = {tuple(lt.lane): k for k, lt in enumerate(lights)}
    first = np.searchsorted(route.lane_index, np.arange(len(route.lanes)))
    out = []
    for k in range(len(route.lanes) - 1):
        ln = route.lanes[k]
        j = by_lane.get((ln.start, ln.end, 0))
        if j is not None:
            out.append(StopLine(float(route.s[first[k + 1]]), j))
    return tuple(out)


def route_zebras(route: Route, crossings) -> tuple[tuple[float, float], ...]:
    """(from, to) route distances where the route's centre line runs over a zebra crossing
    (`Traffic.crossings`, widened by half a metre), in route order."""
    out = []
    for c in crossings:
        (x0, y0), (x1, y1) = c.shape[0], c.shape[-1]
        length = math.hypot(x1 - x0, y1 - y0)
        if length < 1e-6:
            continue
        ux, uy = (x1 - x0) / length, (y1 - y0) / length
        dx, dy = route.x - x0, route.y - y0
        along = dx * ux + dy * uy
        across = dy * ux - dx * uy
        on = np.flatnonzero((np.abs(across) <= c.width / 2 + 0.5) & (along >= -0.5)
                            & (along <= length + 0.5))
        if not len(on):
            continue
        # A route may pass one crossing twice: each run of samples is a pass.
        for run in np.split(on, np.flatnonzero(np.diff(on) > 1) + 1):
            out.append((float(route.s[run[0]]), float(route.s[run[-1]])))
    return tuple(sorted(out))


class RouteHazards:
    """The traffic seen from one route, for one episode.

    `tick` (every physics tick) reads the actors once, finds a collision and a stop line
    crossed on red; `features` (once per env step) fills the hazard vector; `info` gives
    the same in physical units and every actor in the car's frame.

    The per-tick work is a handful of whole-array operations on every actor; the route
    geometry is kept as Python lists, so that the few actors near the path ahead are
    then looked at one by one in plain Python, cheaper than numpy's per-call cost on
    arrays of a few elements.
    """

    def __init__(self, route: Route, traffic: Traffic, speed_limit_mps: float,
                 start_front_s: float) -> None:
        self.route = route
        self.traffic = traffic
        self.speed_limit_mps = speed_limit_mps
        # Stop lines before `start_front_s` (route distance) do not count: behind the front
        # bumper at the start, or too close to stop for.
        self.stops = tuple(sl for sl in route_stop_lines(route, traffic)
                           if sl.s > start_front_s)
        self._next = 0
        self.zebras = route_zebras(route, traffic.crossings)
        self._next_zebra = 0
        self._P = route.x + 1j * route.y
        self._Pl = self._P.tolist()
        self._Tc = np.exp(-1j * route.heading).tolist()  # rotates into each sample's frame
        self._S = route.s.tolist()
        self._H = route.heading.tolist()
        self._SW = [body_sweep(k) for k in route.curvature.tolist()]  # (left, right)
        self._n = len(route.x)
        a = traffic.actors()
        # Per-episode constants as tuples: immutable, so every step's info may share them.
        self._const = {"id": tuple(a.id.tolist()),
                       "kind": tuple(ACTOR_KINDS[k] for k in a.kind.tolist()),
                       "length": tuple(a.length.tolist()), "width": tuple(a.width.tolist())}
        self._kinds = a.kind.tolist()
        self._hl = (a.length / 2).tolist()
        self._hw = (a.width / 2).tolist()
        self._reach = np.hypot(a.length, a.width) / 2 + math.hypot(EGO_HALF_LENGTH_M,
                                                                   EGO_HALF_WIDTH_M)
        self._pose = (0.0, 0.0, 0.0)
        self._actors = a
        self._dz = self._dist = np.zeros(0)
        self.lead: dict[str, Any] | None = None
        self.pedestrian: dict[str, Any] | None = None
        self.walker: dict[str, Any] | None = None
        self.parked: dict[str, Any] | None = None
        self.zebra: dict[str, float] | None = None

    # ---- per tick -----------------------------------------------------------------------

    def read(self, x: float, y: float, yaw: float):
        """Read the actors as they are now, seen from the ego at (x, y, yaw)."""
        a = self.traffic.actors()
        self._actors = a
        self._z = a.x + 1j * a.y
        self._dz = self._z - complex(x, y)
        self._dist = np.abs(self._dz)
        self._pose = (x, y, yaw)
        return a

    def tick(self, i: int, x: float, y: float, yaw: float) -> tuple[str | None, bool]:
        """(class of the actor the ego's footprint overlaps, or None; whether the front
        bumper crossed a stop line on red this tick). Call once per physics tick, after
        `Traffic.step`."""
        a = self.read(x, y, yaw)
        hit = None
        for k in ((self._dist < self._reach) & a.active).nonzero()[0].tolist():
            if _boxes_overlap(x, y, yaw, EGO_HALF_LENGTH_M, EGO_HALF_WIDTH_M, a.x.item(k),
                              a.y.item(k), a.yaw.item(k), self._hl[k], self._hw[k]):
                hit = ACTOR_KINDS[self._kinds[k]]
                break
        red = False
        stops = self.stops
        if self._next < len(stops):
            front = self.front_s(i, x, y)
            while self._next < len(stops) and front >= stops[self._next].s:
                if self.traffic.lights()[stops[self._next].light].state == "r":
                    red = True
                self._next += 1
        return hit, red

    def front_s(self, i: int, x: float, y: float) -> float:
        """Route distance of the front bumper."""
        along = ((complex(x, y) - self._Pl[i]) * self._Tc[i]).real
        return self._S[i] + along + EGO_HALF_LENGTH_M

    def next_light(self, front: float) -> tuple[float, str]:
        """(distance from the front bumper to the next stop line, its light's state), or
        (inf, 'none') when the route has no stop line left."""
        if self._next >= len(self.stops):
            return math.inf, "none"
        sl = self.stops[self._next]
        return sl.s - front, self.traffic.lights()[sl.light].state

    # ---- per env step -------------------------------------------------------------------

    def features(self, i: int, v: float, out: np.ndarray) -> None:
        """Fill `out` (N_HAZARD floats) for the pose of the last `tick` (or `read`)."""
        x, y, _ = self._pose
        out[:] = HAZARD_ABSENT
        out[15] = self.speed_limit_mps / SPEED_SCALE_MPS
        front = self.front_s(i, x, y)
        dist, state = self.next_light(front)
        if dist <= LIGHT_RANGE_M:
            out[3] = 1.0
            out[4] = max(dist, 0.0) / LIGHT_RANGE_M
            out[5 + "Gyr".index(state)] = 1.0
        self.lead = self.pedestrian = self.walker = self.parked = self.zebra = None
        zebras = self.zebras
        while (self._next_zebra < len(zebras)
               and zebras[self._next_zebra][1] + 2 * EGO_HALF_LENGTH_M < front):
            self._next_zebra += 1
        if self._next_zebra < len(zebras):
            z0, z1 = zebras[self._next_zebra]
            if z0 - front <= ZEBRA_RANGE_M:
                near, far = max(z0 - front, 0.0), max(z1 - front, 0.0)
                out[20], out[21], out[22] = 1.0, near / ZEBRA_RANGE_M, min(
                    far / ZEBRA_RANGE_M, 1.0)
                self.zebra = {"distance_m": near, "far_m": far}
        a = self._actors
        cand = ((self._dist < _REACH_M) & a.active).nonzero()[0]
        if not len(cand):
            return
        # The nearest route point, every metre of the window ahead, for the actors in
        # reach; then only those within _NEAR_M of the path, one by one.
        n = self._n
        i0, i1 = max(i - _WINDOW_BACK, 0), min(i + _WINDOW_AHEAD, n - 1)
        zc = self._z[cand]
        d = np.abs(zc[:, None] - self._P[i0:i1 + 1:_COARSE])
        jj = d.argmin(axis=1)
        near = (d.min(axis=1) < _NEAR_M).nonzero()[0]
        if not len(near):
            return
        Pl, Tc, S, H, SW = self._Pl, self._Tc, self._S, self._H, self._SW
        kinds, hls, hws = self._kinds, self._hl, self._hw
        open_end = i1 == n - 1  # past the route's end the path runs on straight
        half_lane = self.route.town.lane_width / 2
        lead = ped = park = None
        lead_gap = ped_gap = park_gap = math.inf
        peds: list[tuple[float, float, int, float, float]] = []
        walkers: list[tuple[float, float, int, float, float]] = []
        for q in near.tolist():
            k = int(cand[q])
            zk = zc.item(q)
            j = i0 + _COARSE * int(jj[q])
            w = (zk - Pl[j]) * Tc[j]
            j = min(max(j + round(w.real / SAMPLE_M), i0), i1)
            if j == i1 and not open_end:
                continue
            w = (zk - Pl[j]) * Tc[j]
            rel = S[j] + w.real - front  # actor centre ahead of the front bumper
            kind = kinds[k]
            # Behind the front bumper only a parked car still counts, while alongside.
            if rel <= -0.2 and kind != PARKED_CAR:
                continue
            lat = w.imag
            dyaw = a.yaw.item(k) - H[j]
            cd, sd = abs(math.cos(dyaw)), abs(math.sin(dyaw))
            hl, hw = hls[k], hws[k]
            along = cd * hl + sd * hw
            gap = rel - along
            free = abs(lat) - (sd * hl + cd * hw)  # path centre line to its near side
            if kind == CAR:
                if (free < SW[j][lat < 0] + CAR_MARGIN_M
                        and gap < min(lead_gap, LEAD_RANGE_M)):
                    lead_gap, lead = gap, (k, a.speed.item(k) * math.cos(dyaw))
            elif kind == PEDESTRIAN:
                if gap <= -EGO_HALF_LENGTH_M or gap >= PED_RANGE_M:
                    continue
                v_lat = a.speed.item(k) * math.sin(dyaw)
                outside = free - SW[j][lat < 0] - PED_MARGIN_M
                towards = -v_lat if lat > 0 else v_lat
                if outside <= 0.0 or (towards > 0.2 and outside < towards * PED_HORIZON_S):
                    (walkers if abs(v_lat) > WALKING_MPS else peds).append(
                        (gap, free, k, lat, v_lat))
            elif (kind == PARKED_CAR and free < half_lane and gap < min(park_gap, PARKED_RANGE_M)
                  and rel + along > -2 * EGO_HALF_LENGTH_M):
                park_gap, park = gap, (k, max(free, 0.0))
        if peds:
            # The nearest; of a group (within PED_GROUP_M of it), the one furthest in.
            first = min(p[0] for p in peds)
            ped_gap, _, *ped = min((p for p in peds if p[0] <= first + PED_GROUP_M),
                                   key=lambda p: p[1])
        if lead is not None:
            g = max(lead_gap, 0.0)
            out[0], out[1] = 1.0, g / LEAD_RANGE_M
            out[2] = min(max((lead[1] - v) / SPEED_SCALE_MPS, -1.0), 1.0)
            self.lead = {"id": lead[0], "gap_m": g, "speed_along_mps": lead[1]}
        if ped is not None:
            self.pedestrian = _person(out, 8, ped_gap, *ped)
        if walkers:
            w_gap, _, *walker = min(walkers)
            self.walker = _person(out, 16, w_gap, *walker)
        if park is not None:
            g = max(park_gap, 0.0)
            out[12], out[13] = 1.0, g / PARKED_RANGE_M
            out[14] = min(park[1] / CLEARANCE_SCALE_M, 1.0)
            self.parked = {"id": park[0], "gap_m": g, "clearance_m": park[1]}

    def found_without(self, i: int, v: float, removed) -> dict[str, dict[str, Any] | None]:
        """The hazards `features` would find at the last pose (route index `i`, speed `v`)
        were the actor rows `removed` not in the traffic: `info`'s lead_car, pedestrian,
        walker and parked_car entries. What the last `features` found is kept, so the
        env's next step is as it would have been."""
        saved = (self._actors, self.lead, self.pedestrian, self.walker, self.parked,
                 self.zebra, self._next_zebra)
        a = self._actors
        active = np.array(a.active, dtype=bool, copy=True)
        rows = [int(k) for k in removed if 0 <= int(k) < len(active)]
        active[rows] = False
        try:
            self._actors = replace(a, active=active)
            self.features(i, v, np.empty(N_HAZARD, dtype=np.float32))
            return {"lead_car": self.lead, "pedestrian": self.pedestrian,
                    "walker": self.walker, "parked_car": self.parked}
        finally:
            (self._actors, self.lead, self.pedestrian, self.walker, self.parked,
             self.zebra, self._next_zebra) = saved

    def info(self, i: int) -> dict[str, Any]:
        """Ground truth for `info`: every actor in the car's frame (x forward, y left, yaw
        relative to the car's), the ego's next stop line and light, the hazards found by
        the last `features`."""
        x, y, yaw = self._pose
        a = self._actors
        w = self._dz * complex(math.cos(yaw), -math.sin(yaw))
        rel_yaw = np.remainder(a.yaw - (yaw - math.pi), 2 * math.pi) - math.pi
        dist, state = self.next_light(self.front_s(i, x, y))
        return {
            "actors": {**self._const, "active": a.active.copy(), "x": w.real, "y": w.imag,
                       "yaw": rel_yaw, "speed": a.speed.copy()},
            "light_state": state,
            "light_id": (self.stops[self._next].light if self._next < len(self.stops)
                         else -1),
            "stop_line_m": float(dist) if dist != math.inf else -1.0,
            "lead_car": self.lead,
            "pedestrian": self.pedestrian,
            "walker": self.walker,
            "parked_car": self.parked,
            "zebra": self.zebra,
        }


def _person(out: np.ndarray, at: int, gap: float, k: int, lat: float, v_lat: float
            ) -> dict[str, Any]:
    """Fill a pedestrian group's four features from `out[at]` on; its `info` entry."""
    g = max(gap, 0.0)
    out[at], out[at + 1] = 1.0, g / PED_RANGE_M
    out[at + 2] = min(max(lat / PED_LATERAL_SCALE_M, -1.0), 1.0)
    out[at + 3] = min(max(v_lat / PED_SPEED_SCALE_MPS, -1.0), 1.0)
    return {"id": k, "distance_m": g, "lateral_m": lat, "lateral_speed_mps": v_lat}


def _boxes_overlap(x: float, y: float, yaw: float, hl: float, hw: float, bx: float,
                   by: float, byaw: float, bhl: float, bhw: float) -> bool:
    """Separating-axis test of two oriented rectangles (centre, yaw, half sizes)."""
    dx, dy = bx - x, by - y
    for axis in (yaw, byaw):
        for ux, uy in ((math.cos(axis), math.sin(axis)), (-math.sin(axis), math.cos(axis))):
            ra = hl * abs(math.cos(yaw) * ux + math.sin(yaw) * uy) + hw * abs(
                -math.sin(yaw) * ux + math.cos(yaw) * uy)
            rb = bhl * abs(math.cos(byaw) * ux + math.sin(byaw) * uy) + bhw * abs(
                -math.sin(byaw) * ux + math.cos(byaw) * uy)
            if abs(dx * ux + dy * uy) > ra + rb:
                return False
    return True
