"""A town as Eclipse SUMO's road network, and the maps between whydrive's lanes and SUMO's.

Each road becomes two SUMO edges (one per direction) between the SUMO nodes of its two
junctions, whose geometry is the road's centre line (arcs as polylines within 5 mm) with
SUMO's default right spread: the driving lane (index 2, 3.5 m) then lies half a lane right
of the centre line, exactly where whydrive's lane is. Beyond it lies the town's 2 m
sidewalk, as two SUMO lanes: a 1 m curb strip that nobody uses (index 1: parked cars stand
half on it) and the 1 m where SUMO's pedestrians walk (index 0). A road that loops back to
its own junction is cut in two mid-way along its longest straight, since SUMO has no edge
from a node to itself.

Edge shapes start and end where the roads meet their junction squares, so netconvert keeps
them as they are. Every junction connector becomes a SUMO connection whose internal lane
has the connector's own centre line as its custom shape (netconvert's own turns are Bezier
curves, up to half a metre off whydrive's arcs). Every junction arm gets a zebra crossing
just inside the junction, past the stop line. The plain-XML files and the `.net.xml` that
netconvert makes from them are cached under a key hashed from the town's JSON.

Coordinates are the town's own: `--offset.disable-normalization` keeps netconvert from
moving the network to the origin. SUMO's lane centre lines then lie within 6 mm of
whydrive's, junction connectors included, in town01, town02 and generated towns
(`SumoNet.deviation`).
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import json
import math
import os
import shutil
import subprocess
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from whydrive.world.geometry import Arc, Piece, Straight, sample_piece
from whydrive.world.town import Lane, Town

LaneIndex = tuple[str, str, int]
"""A whydrive lane as highway-env names it: (from point, to point, 0)."""

NET_FORMAT_VERSION = 6
"""Bumped when the export changes, so cached networks of an older export are rebuilt."""

TICKS_PER_SUMO_STEP = 6
SUMO_DT = 0.2
"""SUMO's step (s): six of whydrive's 1/30 s ticks, so 5 Hz. SUMO's step, moving the ego in
it and reading every actor back were two thirds of a 30 Hz tick's cost in busy traffic;
once every sixth tick they leave `whydrive bench sim --traffic busy` above 5,000 ticks/s
(10 Hz did not: about 4,300). SUMO's car-following model is built for steps of up to 1 s
(its default), so its drivers still react well within a human's reaction time, and 200 ms
is a whole number of SUMO's milliseconds: SUMO's clock and whydrive's agree exactly.
Between steps `Traffic.actors()` carries each actor on at its speed and heading: over at
most 167 ms, a car braking at SUMO's 4.5 m/s^2 is 6 cm off, a pedestrian turning a
corner some 20 cm."""

CROSSING_WIDTH_M = 4.0

DRIVING_LANE, SIDEWALK_LANE = 2, 0
"""Lane indices on each SUMO edge: the sidewalk (0), a curb strip (1), the driving lane (2)."""

CURB_STRIP_M = 1.2
"""The road-side part of the town's sidewalk, where cars park half up on the curb: a SUMO
lane nobody uses, so that SUMO's pedestrians walk the sidewalk's outer part, past them."""

WALKWAY_MIN_M = 0.8  # two abreast: SUMO's striping model lets pedestrians pass each other


def curb_strip(town: Town) -> float:
    """Width of the curb strip in `town` (m): CURB_STRIP_M where the sidewalk leaves
    WALKWAY_MIN_M beside it."""
    return max(0.0, min(CURB_STRIP_M, town.sidewalk_width - WALKWAY_MIN_M))
_CHORD_TOL_M = 0.005  # arcs as polylines: chord error well under the 0.3 m alignment bar


def sumo_home() -> str:
    """SUMO's data directory from the eclipse-sumo wheel, also set as SUMO_HOME if unset."""
    home = os.environ.get("SUMO_HOME")
    if not home:
        import sumo

        home = sumo.SUMO_HOME
        os.environ["SUMO_HOME"] = home
    return home


def sumo_binary(name: str) -> str:
    """Path of a SUMO tool (`netconvert`, `sumo`) from the wheel, or from SUMO_HOME/bin."""
    try:
        import sumo

        path = Path(sumo.SUMO_HOME) / "bin" / name
    except ImportError:
        path = Path(sumo_home()) / "bin" / name
    if not path.exists():
        found = shutil.which(name)
        if found is None:
            raise FileNotFoundError(f"SUMO's {name} is not installed: expected it at {path} "
                                    f"(pip install eclipse-sumo)")
        return found
    return str(path)


def cache_dir() -> Path:
    """Where converted networks are kept: $WHYDRIVE_CACHE/sumo, else ~/.cache/whydrive/sumo."""
    root = os.environ.get("WHYDRIVE_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "whydrive")
    return Path(root) / "sumo"


def town_key(town: Town) -> str:
    """Hash of the town's JSON, the export's version and settings, and SUMO's version: the
    network's cache key."""
    try:
        sumo_version = importlib.metadata.version("eclipse-sumo")
    except importlib.metadata.PackageNotFoundError:
        sumo_version = "?"
    blob = (json.dumps(town.to_dict(), sort_keys=True)
            + f"|net{NET_FORMAT_VERSION}|sumo{sumo_version}|strip{curb_strip(town)}"
            + f"|crossing{CROSSING_WIDTH_M}|chord{_CHORD_TOL_M}")
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


# ---- geometry helpers ---------------------------------------------------------------------


def piece_polyline(piece: Piece) -> list[tuple[float, float]]:
    """A piece as a polyline whose chords stay within `_CHORD_TOL_M` of it."""
    if not isinstance(piece, Arc):
        return [piece.point_at(0.0), piece.point_at(piece.length)]
    step = 2.0 * math.acos(max(-1.0, 1.0 - _CHORD_TOL_M / piece.radius))
    n = max(2, math.ceil(abs(piece.end_phase - piece.start_phase) / step) + 1)
    return [piece.point_at(s) for s in np.linspace(0.0, piece.length, n)]


def _chain_polyline(pieces: list[Piece]) -> list[tuple[float, float]]:
    out: list[tuple[float, float]] = []
    for p in pieces:
        pts = piece_polyline(p)
        out += pts if not out else pts[1:]
    return out


def _fmt(points) -> str:
    return " ".join(f"{x:.4f},{y:.4f}" for x, y in points)


def _parse_shape(s: str) -> np.ndarray:
    return np.array([[float(v) for v in p.split(",")[:2]] for p in s.split()])


def point_polyline_distance(pts: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Distance from each point (n, 2) to a polyline (m, 2)."""
    a, b = poly[:-1], poly[1:]
    ab = b - a
    denom = np.maximum((ab ** 2).sum(1), 1e-12)
    d = pts[:, None, :] - a[None, :, :]
    t = np.clip((d * ab[None]).sum(2) / denom[None], 0.0, 1.0)
    proj = a[None] + t[..., None] * ab[None]
    return np.sqrt(((pts[:, None, :] - proj) ** 2).sum(2)).min(1)


def project_on_polyline(p: tuple[float, float], poly: np.ndarray) -> float:
    """Arc-length position along a polyline of the point nearest `p`."""
    a, b = poly[:-1], poly[1:]
    ab = b - a
    seg = np.sqrt((ab ** 2).sum(1))
    t = np.clip(((np.asarray(p) - a) * ab).sum(1) / np.maximum(seg ** 2, 1e-12), 0.0, 1.0)
    proj = a + t[:, None] * ab
    k = int(np.argmin(((proj - np.asarray(p)) ** 2).sum(1)))
    return float(seg[:k].sum() + t[k] * seg[k])


# ---- the network --------------------------------------------------------------------------


@dataclass(frozen=True)
class SumoSpan:
    """A stretch [start, end] of one SUMO lane, in SUMO's lane positions (metres of the
    edge's length, as `vehicle.getLanePosition` reads them)."""

    lane: str
    start: float
    end: float


@dataclass(frozen=True)
class Crossing:
    """A zebra crossing over the arm `road` of `junction`: its centre line and width."""

    id: str
    junction: str
    road: str
    shape: tuple[tuple[float, float], ...]
    width: float


@dataclass(frozen=True)
class Approach:
    """A road entering a junction: its last whydrive lane, SUMO edge and stop line."""

    junction: str
    road: str
    lane: LaneIndex
    edge: str
    stop_line: tuple[float, float]
    heading: float
    connectors: tuple[LaneIndex, ...]


def lane_index(lane: Lane) -> LaneIndex:
    return (lane.start, lane.end, 0)


class SumoNet:
    """A town's SUMO network (built or found in the cache) and the lane maps.

    `spans[lane_index]`: the SUMO lane stretches a whydrive lane covers, in order (a road
    lane is one stretch of its road's edge, or of two and the short internal lane between
    them where a looping road is cut; a junction connector is one or two internal lanes,
    netconvert splitting turns that cross another). `whydrive_lane(sumo_lane, pos)` maps
    back. `approaches`: every junction arm's incoming lane and stop line; `crossings`: the
    zebras.
    """

    def __init__(self, town: Town, signalised: frozenset[str], directory: Path) -> None:
        self.town = town
        self.signalised = signalised
        self.directory = directory
        self.path = directory / "town.net.xml"
        self._read()

    # ---- building -------------------------------------------------------------------------

    @classmethod
    def build(cls, town: Town, signalised: frozenset[str] | None = None,
              cache: Path | None = None) -> SumoNet:
        """Export `town` and run netconvert once per town (cached by the town's hash).

        `signalised`: the junctions with traffic lights (default: those with a traffic-light
        prop at any approach); the others are priority junctions.
        """
        if signalised is None:
            signalised = frozenset(a.junction for a in light_props(town))
        unknown = signalised - set(town.junction_by_id)
        if unknown:
            raise ValueError(f"signalised junctions {sorted(unknown)} are not junctions of town "
                             f"{town.name!r}: expected ids among {sorted(town.junction_by_id)}")
        root = cache if cache is not None else cache_dir()
        # Every traffic reset builds its town's net: read once per town object, not once
        # per reset (hashing the town and parsing its XML were a tenth of a busy episode).
        # Kept on the town itself, so that the two go together (a net refers to its town).
        mine = town.__dict__.setdefault("_sumo_nets", {})
        net = mine.get((signalised, root))
        if net is not None and net.path.exists():
            return net
        key = town_key(town) + "-" + hashlib.sha256(
            ",".join(sorted(signalised)).encode()).hexdigest()[:8]
        target = root / key
        if not (target / "town.net.xml").exists():
            root.mkdir(parents=True, exist_ok=True)
            tmp = Path(tempfile.mkdtemp(dir=root, prefix=key + ".tmp"))
            try:
                _export(town, signalised, tmp)
                _netconvert(tmp)
                try:
                    os.replace(tmp, target)
                except OSError:
                    # Another process converted the same town first; its copy is as good.
                    if not (target / "town.net.xml").exists():
                        raise
            finally:
                shutil.rmtree(tmp, ignore_errors=True)
        net = mine[(signalised, root)] = cls(town, signalised, target)
        return net

    # ---- reading --------------------------------------------------------------------------

    def _read(self) -> None:
        root = ET.parse(self.path).getroot()
        self.lane_shapes: dict[str, np.ndarray] = {}
        self.lane_lengths: dict[str, float] = {}
        self.geometry_factor: dict[str, float] = {}
        crossings = []
        for e in root.iter("edge"):
            for ln in e.iter("lane"):
                self.lane_shapes[ln.get("id")] = _parse_shape(ln.get("shape"))
                self.lane_lengths[ln.get("id")] = float(ln.get("length"))
                # SUMO measures every lane of an edge by the edge's length, and stretches
                # positions onto each lane's own shape by this factor.
                self.geometry_factor[ln.get("id")] = (
                    _polyline_length(self.lane_shapes[ln.get("id")])
                    / float(ln.get("length")))
            if e.get("function") == "crossing":
                ln = next(e.iter("lane"))
                jid = e.get("id")[1:].rsplit("_", 1)[0]
                road = e.get("crossingEdges").split()[0].rsplit(".", 1)[0]
                crossings.append(Crossing(ln.get("id"), jid, road,
                                          tuple((float(x), float(y)) for x, y in
                                                _parse_shape(ln.get("shape"))),
                                          float(ln.get("width"))))
        self.crossings: tuple[Crossing, ...] = tuple(crossings)
        # Connections: road edge -> road edge via the first internal lane, and internal lane
        # -> next internal lane where netconvert split a turn at an internal junction.
        via: dict[tuple[str, str], str] = {}
        nxt: dict[str, str] = {}
        for c in root.iter("connection"):
            frm, to = c.get("from"), c.get("to")
            if frm.startswith(":"):
                if c.get("via"):
                    nxt[f"{frm}_{c.get('fromLane')}"] = c.get("via")
                continue
            if c.get("via"):
                via[(frm, to)] = c.get("via")
        self.successors: dict[str, list[str]] = {}
        for frm, to in sorted(via):
            self.successors.setdefault(frm, []).append(to)
        town = self.town
        self.parts = {key: [e for e, _ in v] for key, v in road_edges(town).items()}
        self.road_edges: tuple[str, ...] = tuple(e for v in self.parts.values() for e in v)
        spans: dict[LaneIndex, tuple[SumoSpan, ...]] = {}
        back: dict[str, list[tuple[float, float, LaneIndex]]] = {}
        # Road lanes: stretches along their road direction's SUMO lanes (one edge, or two
        # and the internal lane between them where a looping road is cut), cut where each
        # whydrive lane ends.
        for key, lanes in self.road_chains.items():
            edges = self.parts[key]
            path = []
            for i, e in enumerate(edges):
                path.append(f"{e}_{DRIVING_LANE}")
                if i + 1 < len(edges):
                    v = via[(e, edges[i + 1])]
                    path.append(v)
                    while path[-1] in nxt:
                        path.append(nxt[path[-1]])
            marks = [(0, 0.0)] + [self._locate(path, ln.piece.point_at(ln.length))
                                  for ln in lanes[:-1]]
            marks.append((len(path) - 1, self.lane_lengths[path[-1]]))
            for ln, (ia, pa), (ib, pb) in zip(lanes, marks[:-1], marks[1:], strict=True):
                own = []
                for i in range(ia, ib + 1):
                    lo = pa if i == ia else 0.0
                    hi = pb if i == ib else self.lane_lengths[path[i]]
                    if hi > lo or ia == ib:
                        own.append(SumoSpan(path[i], lo, hi))
                        back.setdefault(path[i], []).append((lo, hi, lane_index(ln)))
                spans[lane_index(ln)] = tuple(own)
        # Junction connectors: the chain of internal lanes of their connection.
        self.approaches: list[Approach] = []
        ends = {ln.end: ln for ln in town.lanes if ln.element in town.road_by_id}
        starts = {ln.start: ln for ln in town.lanes if ln.element in town.road_by_id}
        by_arm: dict[str, list[LaneIndex]] = {}
        for ln in town.lanes:
            if ln.element not in town.junction_by_id:
                continue
            a, b = ends[ln.start], starts[ln.end]
            key = (self.parts[(a.element, self.forward[a.id])][-1],
                   self.parts[(b.element, self.forward[b.id])][0])
            if key not in via:
                raise ValueError(f"SUMO network {self.path}: no connection {key[0]} -> {key[1]} "
                                 f"for junction lane {ln.id!r}")
            chain = [via[key]]
            while chain[-1] in nxt:
                chain.append(nxt[chain[-1]])
            spans[lane_index(ln)] = tuple(SumoSpan(v, 0.0, self.lane_lengths[v]) for v in chain)
            for v in chain:
                back.setdefault(v, []).append((0.0, self.lane_lengths[v], lane_index(ln)))
            by_arm.setdefault(a.id, []).append(lane_index(ln))
        for j in town.junctions:
            for arm in j.arms:
                fwd = arm.end == "end"  # a road's forward lanes arrive at its end junction
                last = self.road_chains[(arm.road, fwd)][-1]
                edge = self.parts[(arm.road, fwd)][-1]
                shape = self.lane_shapes[f"{edge}_{DRIVING_LANE}"]
                d = shape[-1] - shape[-2]
                self.approaches.append(Approach(
                    j.id, arm.road, lane_index(last), edge, (float(shape[-1, 0]),
                                                             float(shape[-1, 1])),
                    math.atan2(d[1], d[0]), tuple(by_arm.get(last.id, ()))))
        self.spans = spans
        self._back = {k: sorted(v) for k, v in back.items()}

    @cached_property
    def road_chains(self) -> dict[tuple[str, bool], list[Lane]]:
        return road_chains(self.town)

    @cached_property
    def forward(self) -> dict[str, bool]:
        return {ln.id: fwd for (_, fwd), chain in self.road_chains.items() for ln in chain}

    def _locate(self, path: list[str], p: tuple[float, float]) -> tuple[int, float]:
        """(index into path, lane position) of the road-edge lane point nearest p."""
        best = None
        for i, lane in enumerate(path):
            if lane.startswith(":"):
                continue
            shape = self.lane_shapes[lane]
            d = float(point_polyline_distance(np.asarray([p]), shape)[0])
            if best is None or d < best[0]:
                best = (d, i, project_on_polyline(p, shape) / self.geometry_factor[lane])
        return best[1], best[2]

    def edge_near(self, road: str, forward: bool, x: float, y: float) -> str:
        """The SUMO edge of a road direction whose lane passes nearest (x, y)."""
        edges = self.parts[(road, forward)]
        if len(edges) == 1:
            return edges[0]
        d = [float(point_polyline_distance(np.array([[x, y]]),
                                           self.lane_shapes[f"{e}_{DRIVING_LANE}"])[0])
             for e in edges]
        return edges[int(np.argmin(d))]

    def whydrive_lane(self, sumo_lane: str, pos: float) -> LaneIndex | None:
        """The whydrive lane at `pos` metres along SUMO lane `sumo_lane` (None: a sidewalk,
        crossing or walking area)."""
        spans = self._back.get(sumo_lane)
        if not spans:
            return None
        for a, b, idx in spans:
            if pos <= b:
                return idx
        return spans[-1][2]

    def deviation(self, step: float = 0.5) -> dict[LaneIndex, float]:
        """Per whydrive lane, the largest distance (m) between its centre line and SUMO's
        lane shape over the stretch it maps to, measured both ways."""
        out: dict[LaneIndex, float] = {}
        for ln in self.town.lanes:
            idx = lane_index(ln)
            polys = [_cut(self.lane_shapes[s.lane], s.start * self.geometry_factor[s.lane],
                          s.end * self.geometry_factor[s.lane]) for s in self.spans[idx]]
            sumo_pts = np.concatenate(polys)
            ours = sample_piece(ln.piece, step)
            dense = sample_piece(ln.piece, 0.05)
            d1 = float(np.min([point_polyline_distance(ours, p) for p in polys], axis=0).max())
            d2 = float(point_polyline_distance(sumo_pts, dense).max())
            out[idx] = max(d1, d2)
        return out


def _polyline_length(poly: np.ndarray) -> float:
    return float(np.sqrt((np.diff(poly, axis=0) ** 2).sum(1)).sum())


def _cut(poly: np.ndarray, a: float, b: float) -> np.ndarray:
    """The part of a polyline between arc lengths a and b."""
    seg = np.sqrt((np.diff(poly, axis=0) ** 2).sum(1))
    s = np.concatenate([[0.0], np.cumsum(seg)])
    a, b = max(0.0, a), min(float(s[-1]), b)
    inner = poly[(s > a) & (s < b)]
    pa = np.array([np.interp(a, s, poly[:, 0]), np.interp(a, s, poly[:, 1])])
    pb = np.array([np.interp(b, s, poly[:, 0]), np.interp(b, s, poly[:, 1])])
    return np.vstack([pa, inner, pb])


def road_chains(town: Town) -> dict[tuple[str, bool], list[Lane]]:
    """The whydrive lanes of each road direction ((road, forward)), in driving order."""
    out: dict[tuple[str, bool], list[Lane]] = {}
    for r in town.roads:
        own = [ln for ln in town.lanes if ln.element == r.id]
        ends = {ln.end for ln in own}
        nexts = {ln.start: ln for ln in own}
        p0 = r.pieces[0].point_at(0.0)
        for head in (ln for ln in own if ln.start not in ends):
            chain = [head]
            while chain[-1].end in nexts:
                chain.append(nexts[chain[-1].end])
            q = head.piece.point_at(0.0)
            # The forward lanes start next to the road's first point.
            fwd = math.hypot(q[0] - p0[0], q[1] - p0[1]) < town.lane_width
            out[(r.id, fwd)] = chain
    return out


def split_piece(town: Town, road_id: str) -> int | None:
    """For a road that leaves and re-enters the same junction, the index of its longest
    straight piece, which is cut at its middle into two SUMO edges (SUMO has no edge from a
    node to itself); None for every other road."""
    r = town.road_by_id[road_id]
    if r.start != r.end:
        return None
    straights = [(p.length, i) for i, p in enumerate(r.pieces) if isinstance(p, Straight)]
    if not straights:
        raise ValueError(f"town {town.name!r}: road {road_id!r} loops back to junction "
                         f"{r.start!r} without a straight piece to cut it at; expected one")
    return max(straights)[1]


def road_edges(town: Town) -> dict[tuple[str, bool], list[tuple[str, list[Piece]]]]:
    """The SUMO edges of each road direction ((road, forward)) in driving order, with the
    centre-line pieces each one follows."""
    out: dict[tuple[str, bool], list[tuple[str, list[Piece]]]] = {}
    for r in town.roads:
        k = split_piece(town, r.id)
        for fwd in (True, False):
            d = "f" if fwd else "b"
            pieces = list(r.pieces) if fwd else [p.reversed() for p in reversed(r.pieces)]
            if k is None:
                out[(r.id, fwd)] = [(f"{r.id}.{d}", pieces)]
                continue
            kd = k if fwd else len(pieces) - 1 - k
            p = pieces[kd]
            mid = p.point_at(p.length / 2)
            out[(r.id, fwd)] = [(f"{r.id}.{d}0", [*pieces[:kd], Straight(p.start, mid)]),
                                (f"{r.id}.{d}1", [Straight(mid, p.end), *pieces[kd + 1:]])]
    return out


@dataclass(frozen=True)
class LightProp:
    """A traffic-light prop and the junction approach (junction, road) it stands at."""

    prop: int
    junction: str
    road: str
    x: float
    y: float


def light_props(town: Town) -> list[LightProp]:
    """The town's traffic-light props matched to the approach they stand at: the nearest
    arm whose incoming lane ends within 8 m, on its right."""
    out = []
    half = town.lane_width / 2
    for i, p in enumerate(town.props):
        if p.kind != "traffic_light":
            continue
        best = None
        for j in town.junctions:
            for a in j.arms:
                d = (-a.direction[0], -a.direction[1])
                stop = (j.center[0] + j.half_size * a.direction[0] + half * d[1],
                        j.center[1] + j.half_size * a.direction[1] - half * d[0])
                dist = math.hypot(p.x - stop[0], p.y - stop[1])
                # Right of the incoming direction d is (d_y, -d_x).
                side = (p.x - stop[0]) * d[1] - (p.y - stop[1]) * d[0]
                if dist < 8.0 and side > 0 and (best is None or dist < best[0]):
                    best = (dist, j.id, a.road)
        if best is not None:
            out.append(LightProp(i, best[1], best[2], p.x, p.y))
    return out


def _export(town: Town, signalised: frozenset[str], out: Path) -> None:
    """Plain-XML nodes, edges and connections (with crossings) of `town` into `out`."""
    speed = town.speed_limit
    nodes = ET.Element("nodes")
    for j in town.junctions:
        ET.SubElement(nodes, "node", id=j.id, x=f"{j.center[0]:.4f}", y=f"{j.center[1]:.4f}",
                      type="traffic_light" if j.id in signalised else "priority")
    edges = ET.Element("edges")
    parts = road_edges(town)
    strip = curb_strip(town)
    for r in town.roads:
        for fwd in (True, False):
            own = parts[(r.id, fwd)]
            ends = (r.start, r.end) if fwd else (r.end, r.start)
            stops = [ends[0]] + [f"{r.id}.m"] * (len(own) - 1) + [ends[1]]
            for (edge, pieces), a, b in zip(own, stops[:-1], stops[1:], strict=True):
                e = ET.SubElement(edges, "edge", id=edge, attrib={"from": a, "to": b},
                                  numLanes="3", speed=f"{speed:.4f}",
                                  shape=_fmt(_chain_polyline(pieces)))
                ET.SubElement(e, "lane", index=str(SIDEWALK_LANE), allow="pedestrian",
                              width=f"{town.sidewalk_width - strip:.4f}")
                ET.SubElement(e, "lane", index="1", disallow="all", width=f"{strip:.4f}")
                ET.SubElement(e, "lane", index=str(DRIVING_LANE), disallow="pedestrian",
                              width=f"{town.lane_width}")
        if len(parts[(r.id, True)]) > 1:
            mx, my = parts[(r.id, True)][1][1][0].start
            ET.SubElement(nodes, "node", id=f"{r.id}.m", x=f"{mx:.4f}", y=f"{my:.4f}",
                          type="priority")
    cons = ET.Element("connections")
    road_ends = {ln.end: ln for ln in town.lanes if ln.element in town.road_by_id}
    road_starts = {ln.start: ln for ln in town.lanes if ln.element in town.road_by_id}
    fwd_of = {ln.id: fwd for (_, fwd), chain in road_chains(town).items() for ln in chain}
    for ln in town.lanes:
        if ln.element not in town.junction_by_id:
            continue
        a, b = road_ends[ln.start], road_starts[ln.end]
        ET.SubElement(cons, "connection", attrib={
            "from": parts[(a.element, fwd_of[a.id])][-1][0],
            "to": parts[(b.element, fwd_of[b.id])][0][0],
            "fromLane": str(DRIVING_LANE), "toLane": str(DRIVING_LANE),
            "shape": _fmt(piece_polyline(ln.piece))})
    for j in town.junctions:
        for a in j.arms:
            # The arm's two edges at this junction: leaving it and arriving at it.
            out_dir = a.end == "start"
            leaving = parts[(a.road, out_dir)][0][0]
            arriving = parts[(a.road, not out_dir)][-1][0]
            ET.SubElement(cons, "crossing", node=j.id, edges=f"{leaving} {arriving}",
                          priority="false", width=f"{CROSSING_WIDTH_M}")
    for name, el in (("town.nod.xml", nodes), ("town.edg.xml", edges), ("town.con.xml", cons)):
        ET.ElementTree(el).write(out / name, encoding="utf-8", xml_declaration=True)


def _netconvert(d: Path) -> None:
    args = [sumo_binary("netconvert"), "--node-files", "town.nod.xml",
            "--edge-files", "town.edg.xml", "--connection-files", "town.con.xml",
            "--output-file", "town.net.xml",
            "--offset.disable-normalization", "true", "--no-turnarounds", "true",
            "--precision", "4", "--tls.default-type", "static", "--walkingareas", "true",
            "--crossings.guess", "false", "--sidewalks.guess", "false",
            "--no-warnings", "true"]
    res = subprocess.run(args, cwd=d, capture_output=True, text=True, env={
        **os.environ, "SUMO_HOME": sumo_home()})
    if res.returncode != 0 or not (d / "town.net.xml").exists():
        raise RuntimeError(f"netconvert failed on {d}: {res.stderr.strip() or res.stdout}")
