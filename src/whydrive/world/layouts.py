"""Town layouts: the two embedded towns and the procedural generator.

Both start from a block grid: nodes on integer grid coordinates joined by axis-aligned
edges. A node with three edges is a T-junction, a node with two perpendicular edges a curve
(a corner rounded with a circular arc), two collinear edges a plain straight. Four-way
crossings and dead ends are not allowed: the paper's towns have T-junctions only, and a dead
end would need a U-turn. Because edges only meet at nodes, roads can never overlap.

`town01` follows the topology of CARLA's Town 1: a long outer loop with parallel streets,
joined by T-junctions, and corners. `town02` follows CARLA's Town 2: smaller, a different
layout, tighter curves. town02 is for testing only; nothing trains on it.
"""

from __future__ import annotations

import itertools
import math
import random
from pathlib import Path

import networkx as nx

from whydrive.world.geometry import Arc, Piece, Straight
from whydrive.world.maneuver import Maneuver
from whydrive.world.props import place_props
from whydrive.world.town import Arm, Junction, Lane, Road, Town

GridNode = tuple[int, int]

JUNCTION_HALF_SIZE_M = 10.0
"""Distance from a junction centre to where its roads begin. With 3.5 m lanes, the right
turn inside a junction has a radius of 8.25 m and the left turn 11.75 m."""


def _path(*nodes: GridNode) -> list[tuple[GridNode, GridNode]]:
    return [(a, b) for a, b in itertools.pairwise(nodes)]


def _line(a: GridNode, b: GridNode) -> list[tuple[GridNode, GridNode]]:
    """Unit grid edges on the straight line from a to b."""
    (x0, y0), (x1, y1) = a, b
    n = max(abs(x1 - x0), abs(y1 - y0))
    sx, sy = (x1 - x0) // n, (y1 - y0) // n
    return [((x0 + k * sx, y0 + k * sy), (x0 + (k + 1) * sx, y0 + (k + 1) * sy)) for k in range(n)]


def town01_edges() -> list[tuple[GridNode, GridNode]]:
    """CARLA Town 1's topology on a 7 x 5 grid: 14 T-junctions, 8 curves."""
    e = []
    e += _line((0, 0), (6, 0)) + _line((0, 4), (6, 4))        # bottom and top streets
    e += _line((0, 0), (0, 4)) + _line((6, 0), (6, 4))        # left and right streets
    e += _line((2, 0), (2, 4)) + _line((4, 0), (4, 4))        # two cross streets
    e += _line((0, 2), (2, 2)) + _line((4, 2), (6, 2))        # middle streets
    e += _path((2, 3), (3, 3), (3, 2), (3, 1), (4, 1))        # a chicane between blocks
    e += _path((4, 3), (5, 3), (5, 4))                        # a dog-leg to the top street
    e += _path((0, 1), (1, 1), (1, 0))                        # a dog-leg to the bottom street
    return e


def town02_edges() -> list[tuple[GridNode, GridNode]]:
    """CARLA Town 2's style on a 5 x 4 grid: a smaller town, 6 T-junctions, 6 curves."""
    e = []
    e += _line((0, 0), (4, 0)) + _line((0, 3), (4, 3))
    e += _line((0, 0), (0, 3)) + _line((4, 0), (4, 3))
    e += _line((2, 0), (2, 3))
    e += _line((0, 1), (2, 1))
    e += _path((2, 2), (3, 2), (3, 1), (4, 1))
    return e


TOWN01 = {"edges": town01_edges, "spacing": (70.0, 60.0), "radii": (15.0, 20.0, 25.0, 30.0),
          "seed": 1}
TOWN02 = {"edges": town02_edges, "spacing": (55.0, 50.0), "radii": (11.0, 13.0, 16.0),
          "seed": 2}


def resolve_town(spec: str) -> Town:
    """`town01`, `town02`, a town JSON file, or `generated:SEED[:COLSxROWS]`."""
    if spec == "town01":
        return build_town("town01", TOWN01["edges"](), TOWN01["spacing"], TOWN01["radii"],
                          TOWN01["seed"])
    if spec == "town02":
        return build_town("town02", TOWN02["edges"](), TOWN02["spacing"], TOWN02["radii"],
                          TOWN02["seed"])
    if spec.startswith("generated:"):
        parts = spec.split(":")
        try:
            seed = int(parts[1])
            size = tuple(int(v) for v in parts[2].split("x")) if len(parts) > 2 else (5, 5)
        except (ValueError, IndexError):
            raise ValueError(f"town {spec!r}: expected generated:SEED[:COLSxROWS]") from None
        return generate_town(seed, size if len(size) == 2 else (size[0], size[0]))
    path = Path(spec)
    if path.suffix == ".json" or path.exists():
        return Town.load(path)
    raise ValueError(f"unknown town {spec!r}: expected town01, town02, a .json town file "
                     f"or generated:SEED[:COLSxROWS]")


def _unit(a: tuple[float, float], b: tuple[float, float]) -> tuple[float, float]:
    dx, dy = b[0] - a[0], b[1] - a[1]
    n = math.hypot(dx, dy)
    return (dx / n, dy / n)


def _cross(a: tuple[float, float], b: tuple[float, float]) -> float:
    return a[0] * b[1] - a[1] * b[0]


def _corner_arc(corner: tuple[float, float], u_in: tuple[float, float],
                u_out: tuple[float, float], radius: float) -> Arc:
    """The arc of `radius` rounding a corner entered along u_in and left along u_out."""
    cx = corner[0] - radius * u_in[0] + radius * u_out[0]
    cy = corner[1] - radius * u_in[1] + radius * u_out[1]
    start = math.atan2(-u_out[1], -u_out[0])
    end = math.atan2(u_in[1], u_in[0])
    ccw = _cross(u_in, u_out) > 0
    delta = (end - start) % (2 * math.pi)
    if not ccw:
        delta -= 2 * math.pi
    return Arc((cx, cy), radius, start, start + delta)


def build_town(name: str, edges: list[tuple[GridNode, GridNode]],
               spacing: tuple[float, float], radii: tuple[float, ...], seed: int,
               lane_width: float = 3.5, sidewalk_width: float = 2.0,
               prop_density: float = 1.0) -> Town:
    """Turn a block grid into a Town: roads with rounded corners, junction connectors, props."""
    g = nx.Graph()
    g.add_edges_from(edges)
    rng = random.Random(seed)
    for n, deg in g.degree():
        if deg == 1:
            raise ValueError(f"town {name!r}: grid node {n} is a dead end")
        if deg == 4:
            raise ValueError(f"town {name!r}: grid node {n} is a four-way crossing; "
                             f"towns have T-junctions only")
    if not nx.is_connected(g):
        raise ValueError(f"town {name!r}: the road grid is not connected")
    junction_nodes = sorted(n for n, d in g.degree() if d == 3)
    if not junction_nodes:
        raise ValueError(f"town {name!r}: a town needs at least one T-junction")

    def world(n: GridNode) -> tuple[float, float]:
        return (n[0] * spacing[0], n[1] * spacing[1])

    jid = {n: f"j{k}" for k, n in enumerate(junction_nodes)}
    # Trace each road from a junction arm to the next junction.
    seen: set[frozenset] = set()
    chains: list[list[GridNode]] = []
    for j in junction_nodes:
        for nb in sorted(g.neighbors(j)):
            if frozenset((j, nb)) in seen:
                continue
            chain = [j, nb]
            seen.add(frozenset((j, nb)))
            while g.degree(chain[-1]) == 2:
                nxt = next(m for m in sorted(g.neighbors(chain[-1])) if m != chain[-2])
                seen.add(frozenset((chain[-1], nxt)))
                chain.append(nxt)
            chains.append(chain)

    roads: list[Road] = []
    arms: dict[GridNode, list[Arm]] = {j: [] for j in junction_nodes}
    for k, chain in enumerate(chains):
        rid = f"r{k}"
        pts = [world(n) for n in chain]
        # Keep only the corners: drop nodes where the road runs straight on.
        corners = [pts[0]] + [pts[i] for i in range(1, len(pts) - 1)
                              if abs(_cross(_unit(pts[i - 1], pts[i]),
                                            _unit(pts[i], pts[i + 1]))) > 0.5] + [pts[-1]]
        pieces: list[Piece] = []
        u0 = _unit(corners[0], corners[1])
        cur = (corners[0][0] + JUNCTION_HALF_SIZE_M * u0[0],
               corners[0][1] + JUNCTION_HALF_SIZE_M * u0[1])
        for i in range(1, len(corners)):
            u_in = _unit(corners[i - 1], corners[i])
            if i < len(corners) - 1:
                u_out = _unit(corners[i], corners[i + 1])
                arc = _corner_arc(corners[i], u_in, u_out, rng.choice(radii))
                target = arc.point_at(0.0)
            else:
                arc = None
                target = (corners[-1][0] - JUNCTION_HALF_SIZE_M * u_in[0],
                          corners[-1][1] - JUNCTION_HALF_SIZE_M * u_in[1])
            straight = Straight(cur, target)
            # A radius too large for the block would make this straight run backwards.
            if straight.length < 1.0 or _dot(_unit(cur, target), u_in) < 0.99:
                raise ValueError(f"town {name!r}: road {rid} is too short for its curves; "
                                 f"increase the grid spacing or reduce the radii")
            pieces.append(straight)
            if arc is not None:
                pieces.append(arc)
                cur = arc.point_at(arc.length)
        u_last = _unit(corners[-2], corners[-1])
        road = Road(rid, jid[chain[0]], jid[chain[-1]], tuple(pieces))
        roads.append(road)
        arms[chain[0]].append(Arm(rid, "start", u0))
        arms[chain[-1]].append(Arm(rid, "end", (-u_last[0], -u_last[1])))

    junctions = tuple(Junction(jid[n], world(n), JUNCTION_HALF_SIZE_M, tuple(arms[n]))
                      for n in junction_nodes)
    piece_count = {r.id: len(r.pieces) for r in roads}
    lanes = _road_lanes(roads, lane_width) + _junction_lanes(junctions, piece_count, lane_width)
    props = place_props(roads, junctions, lanes, lane_width, sidewalk_width, seed,
                        prop_density)
    return Town(name, seed, tuple(roads), junctions, tuple(lanes), props, lane_width,
                sidewalk_width, source=f"<built-in {name}>")


def _point_name(road: str, forward: bool, k: int) -> str:
    return f"{road}{'f' if forward else 'b'}{k}"


def _road_lanes(roads: list[Road], lane_width: float) -> list[Lane]:
    half = lane_width / 2
    lanes = []
    for r in roads:
        for forward in (True, False):
            seq = r.pieces if forward else tuple(p.reversed() for p in reversed(r.pieces))
            for k, piece in enumerate(seq):
                lane_piece = piece.offset(-half)  # right-hand traffic: half a lane right
                if isinstance(piece, Arc):
                    man = Maneuver.TURN_LEFT if piece.ccw else Maneuver.TURN_RIGHT
                else:
                    man = Maneuver.GO_STRAIGHT
                a, b = _point_name(r.id, forward, k), _point_name(r.id, forward, k + 1)
                lanes.append(Lane(f"{a}-{b}", a, b, r.id, man, lane_piece))
    return lanes


def _junction_lanes(junctions: tuple[Junction, ...], piece_count: dict[str, int],
                    lane_width: float) -> list[Lane]:
    """Connectors from every incoming lane to the outgoing lane of each other arm."""
    half = lane_width / 2
    lanes = []
    for j in junctions:
        for a_in in j.arms:
            for a_out in j.arms:
                if a_in is a_out:
                    continue
                d = (-a_in.direction[0], -a_in.direction[1])  # travel direction entering
                e = a_out.direction
                J = j.half_size
                cx, cy = j.center
                # Right of direction (x, y) is (y, -x).
                start = (cx + J * a_in.direction[0] + half * d[1],
                         cy + J * a_in.direction[1] - half * d[0])
                end = (cx + J * e[0] + half * e[1], cy + J * e[1] - half * e[0])
                turn = _cross(d, e)
                if abs(turn) < 0.5:
                    piece: Piece = Straight(start, end)
                    man = Maneuver.GO_STRAIGHT
                else:
                    corner = (cx + J * (a_in.direction[0] + e[0]),
                              cy + J * (a_in.direction[1] + e[1]))
                    radius = math.hypot(start[0] - corner[0], start[1] - corner[1])
                    phase0 = math.atan2(start[1] - corner[1], start[0] - corner[0])
                    phase1 = math.atan2(end[1] - corner[1], end[0] - corner[0])
                    delta = (phase1 - phase0) % (2 * math.pi)
                    if turn < 0:
                        delta -= 2 * math.pi
                    piece = Arc(corner, radius, phase0, phase0 + delta)
                    man = (Maneuver.TURN_LEFT_AT_JUNCTION if turn > 0
                           else Maneuver.TURN_RIGHT_AT_JUNCTION)
                src = _arm_in_point(a_in, piece_count[a_in.road])
                dst = _arm_out_point(a_out)
                lanes.append(Lane(f"{j.id}:{src}-{dst}", src, dst, j.id, man, piece))
    return lanes


def _arm_in_point(a: Arm, n_pieces: int) -> str:
    # Arriving at a road's start means driving its backward lane to its last point.
    return _point_name(a.road, a.end == "end", n_pieces)


def _arm_out_point(a: Arm) -> str:
    return _point_name(a.road, a.end == "start", 0)


def _dot(a: tuple[float, float], b: tuple[float, float]) -> float:
    return a[0] * b[0] + a[1] * b[1]


def generate_town(seed: int, size: int | tuple[int, int] = 5) -> Town:
    """A procedural town on a cols x rows block grid.

    Starts from the full grid and removes edges in a seeded order until no four-way
    crossing is left (and, with some probability, more, to make corners), never creating a
    dead end and never disconnecting the grid. The result is re-drawn until its lane graph is
    strongly connected, so every goal is reachable from every start.
    """
    cols, rows = (size, size) if isinstance(size, int) else size
    if cols < 2 or rows < 2:
        raise ValueError(f"generated town size {cols}x{rows}: expected at least 2x2 blocks")
    rng = random.Random(seed)
    for _attempt in range(200):
        g = nx.grid_2d_graph(cols, rows)
        edges = list(g.edges())
        rng.shuffle(edges)
        p_extra = rng.uniform(0.15, 0.35)
        for _pass in range(3):
            for u, v in edges:
                if not g.has_edge(u, v) or g.degree(u) < 3 or g.degree(v) < 3:
                    continue
                if g.degree(u) == 4 or g.degree(v) == 4 or rng.random() < p_extra:
                    g.remove_edge(u, v)
                    if not nx.is_connected(g):
                        g.add_edge(u, v)
        if any(d == 4 for _, d in g.degree()) or not any(d == 3 for _, d in g.degree()):
            continue
        spacing = (rng.choice((60.0, 70.0, 80.0)), rng.choice((55.0, 60.0, 70.0)))
        # Two curves can share one block side, so each radius fits half of it.
        r_max = min(spacing) / 2 - 1.0
        radii = tuple(sorted(rng.sample([r for r in (10.0, 12.0, 15.0, 18.0, 22.0, 26.0, 30.0)
                                         if r <= r_max], 3)))
        town = build_town(f"generated-{seed}-{cols}x{rows}", list(g.edges()), spacing, radii,
                          seed)
        if nx.is_strongly_connected(town.graph):
            return town
    raise RuntimeError(f"could not generate a connected town for seed {seed} size {size}")
