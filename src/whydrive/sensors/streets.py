"""The streets of the town mesh: asphalt with its markings (dashed centre line, solid edge
lines, stop lines at the junction approaches), curbs and raised sidewalks along every road;
junctions as a fan of asphalt bounded by rounded curbs; the ground as a grid of grass.

Also what the other parts of the town mesh share: `BuildContext` (the town, its look, the
mirror sign, the noise fields and per-object RNGs) and sampling along road pieces.

Markings float `MARK_Z` above the asphalt and the grass lies below it; with the camera's
near plane that keeps depth precision far from z-fighting, out to the far plane.
"""

from __future__ import annotations

import math

import numpy as np

from whydrive.sensors.appearance import RGB, Appearance
from whydrive.sensors.mesh import (
    BOTH,
    NEAR,
    PRIO_GRASS,
    PRIO_MARK,
    PRIO_PROP,
    PRIO_ROAD,
    MeshBuilder,
    boxes,
    grid_tris,
)
from whydrive.sensors.noise import NoiseField
from whydrive.world.geometry import Piece, Straight
from whydrive.world.town import Junction, Road, Town

ROAD_Z = 0.0
SIDEWALK_Z = 0.15
GRASS_Z = -0.05
MARK_Z = 0.012
GRASS_CELL_M = 15.0
GROUND_MARGIN_M = 320.0
"""Grass reaches this far beyond the town, past the far plane, so the horizon is never bare."""

_CURB_STONE_M = 0.25
_RAIL_IN_M = 0.45  # the guard rail's face, from the curb's edge
_RAIL_Z = (0.45, 0.8)
_RAIL_POST_M = 2.5
_EDGE_LINE_IN_M = 0.3  # edge line centre, inside the curb
_LINE_W = 0.15
_DASH_M, _GAP_M = 3.0, 5.0
_SOLID_NEAR_JUNCTION_M = 12.0

# ---- piece sampling -------------------------------------------------------------------------


def piece_xy(piece: Piece, s: np.ndarray, lateral: float | np.ndarray = 0.0) -> np.ndarray:
    """Points (..., 2) at arc lengths `s` and lateral offsets (left positive), vectorised."""
    s = np.asarray(s, dtype=np.float64)
    lateral = np.asarray(lateral, dtype=np.float64)
    if isinstance(piece, Straight):
        h = piece.heading_at(0.0)
        c, sn = math.cos(h), math.sin(h)
        return np.stack([piece.start[0] + s * c - lateral * sn,
                         piece.start[1] + s * sn + lateral * c], axis=-1)
    sign = 1.0 if piece.ccw else -1.0
    r = piece.radius - sign * lateral
    ph = piece.start_phase + sign * s / piece.radius
    return np.stack([piece.center[0] + r * np.cos(ph), piece.center[1] + r * np.sin(ph)], axis=-1)


def piece_left(piece: Piece, s: np.ndarray) -> np.ndarray:
    """Unit left normals (n, 2) of a piece at arc lengths `s`."""
    s = np.asarray(s, dtype=np.float64)
    if isinstance(piece, Straight):
        h = piece.heading_at(0.0)
        return np.tile([-math.sin(h), math.cos(h)], (len(s), 1))
    sign = 1.0 if piece.ccw else -1.0
    ph = piece.start_phase + sign * s / piece.radius
    return np.stack([-sign * np.cos(ph), -sign * np.sin(ph)], axis=-1)  # towards the centre


def sample_s(piece: Piece, s0: float, s1: float, straight_step: float = 12.0,
             arc_step: float = 2.0) -> np.ndarray:
    """Arc lengths from s0 to s1, both included, every few metres (finer on arcs)."""
    step = straight_step if isinstance(piece, Straight) else min(arc_step, piece.radius * 0.15)
    n = max(1, int(math.ceil((s1 - s0) / step - 1e-9)))
    return np.linspace(s0, s1, n + 1)



# ---- the build context ----------------------------------------------------------------------


class BuildContext:
    """What every part of the town mesh needs: the town, the appearance, the mirror sign,
    noise, RNGs."""

    def __init__(self, town: Town, app: Appearance, seed: int) -> None:
        self.town = town
        self.app = app
        self.seed = seed
        self.mx = -1.0 if app.mirror_x else 1.0
        self.w = town.lane_width  # road centre line to curb
        self.sw = town.sidewalk_width
        self.k = app.texture_noise
        self.n_big = NoiseField(seed, 14.0, 512.0)
        self.n_mid = NoiseField(seed + 1, 4.0, 128.0)
        self.n_fine = NoiseField(seed + 2, 1.2, 64.0)

    def noise(self, field: NoiseField, xy: np.ndarray) -> np.ndarray:
        """A noise field at world points, taken at mirrored x for a mirrored look."""
        return field(self.mx * xy[..., 0], xy[..., 1])

    def rng(self, *key: int) -> np.random.Generator:
        return np.random.default_rng([self.seed & 0xFFFFFFFF, *key])

    def jitter(self, rng: np.random.Generator, col: RGB, scale: float = 1.0) -> np.ndarray:
        """A colour varied per object: brightness and a little hue."""
        j = self.app.color_jitter * scale
        return np.clip(np.asarray(col) * (1 + rng.uniform(-j, j, 3) * 0.5) * (
            1 + rng.uniform(-j, j)), 0.0, 1.0)


def road_samples(town: Town) -> np.ndarray:
    """Road centre-line points every 2 m and junction centres, for distances to the road."""
    pts = [piece_xy(p, sample_s(p, 0.0, p.length, 2.0, 2.0)) for r in town.roads for p in r.pieces]
    pts += [np.array([j.center]) for j in town.junctions]
    return np.concatenate(pts)


def add_streets(b: MeshBuilder, ctx: BuildContext) -> None:
    """Every road and junction of the town, then the ground under it."""
    for road in ctx.town.roads:
        _road(b, ctx, road)
    for j in ctx.town.junctions:
        _junction(b, ctx, j)
    _ground(b, ctx)


# ---- roads ----------------------------------------------------------------------------------


def _asphalt_color(ctx: BuildContext, xy: np.ndarray) -> np.ndarray:
    """Asphalt albedo at points: patches of wear and repair from noise."""
    k = ctx.k
    shade = 1 + k * (0.06 * ctx.noise(ctx.n_big, xy) + 0.035 * ctx.noise(ctx.n_mid, xy)
                     + 0.025 * ctx.noise(ctx.n_fine, xy))
    return np.asarray(ctx.app.road_color) * shade[..., None]


def _flat_strip(b: MeshBuilder, piece: Piece, s: np.ndarray, lats: np.ndarray, z: float,
                col, prio: int, lod: int = BOTH) -> np.ndarray:
    """A flat strip along a piece across lateral offsets `lats`; returns its points (n, m, 2)
    so that callers can colour them (pass col=None to colour later)."""
    lats = np.asarray(lats, dtype=np.float64)
    xy = piece_xy(piece, s[None, :], lats[:, None])  # (m lats, n s, 2)
    if col is not None:
        pos = np.concatenate([xy.reshape(-1, 2), np.full((xy.shape[0] * xy.shape[1], 1), z)], 1)
        b.add(pos, (0.0, 0.0, 1.0), col, grid_tris(len(lats), len(s)), prio, lod)
    return xy


def _wall_strip(b: MeshBuilder, piece: Piece, s: np.ndarray, lat: float, z0: float, z1: float,
                facing: float, col, prio: int, lod: int = BOTH) -> None:
    """A vertical face along a piece at `lat`, facing left (facing=+1) or right (-1)."""
    xy = piece_xy(piece, s, lat)
    n = len(s)
    pos = np.column_stack([np.concatenate([xy, xy]), np.r_[np.full(n, z0), np.full(n, z1)]])
    nrm = np.column_stack([np.concatenate([piece_left(piece, s)] * 2) * facing, np.zeros(2 * n)])
    b.add(pos, nrm, col, grid_tris(2, n), prio, lod)


def _road(b: MeshBuilder, ctx: BuildContext, road: Road) -> None:
    app, w = ctx.app, ctx.w
    offset = 0.0
    dashes = _dash_intervals(road.length)
    lats = np.array([-w, 0.0, w])  # across the asphalt: curb, centre line, curb
    for piece in road.pieces:
        L = piece.length
        s = sample_s(piece, 0.0, L)
        xy = _flat_strip(b, piece, s, lats, ROAD_Z, None, PRIO_ROAD)
        col = _asphalt_color(ctx, xy)
        pos = np.concatenate([xy.reshape(-1, 2), np.full((xy.size // 2, 1), ROAD_Z)], 1)
        b.add(pos, (0.0, 0.0, 1.0), col.reshape(-1, 3), grid_tris(len(lats), len(s)), PRIO_ROAD)
        for side in (1.0, -1.0):
            # The curb's face is 15 cm tall: less than a pixel from LOD_M away.
            _wall_strip(b, piece, s, side * w, ROAD_Z, SIDEWALK_Z, -side, app.curb_color,
                        PRIO_ROAD, NEAR)
            _flat_strip(b, piece, s, [side * w, side * (w + _CURB_STONE_M)], SIDEWALK_Z,
                        app.curb_color, PRIO_ROAD)
            # (No face down to the grass at the sidewalk's outer edge: it faces away from
            # every road, so the camera never sees it.)
            _sidewalk(b, ctx, piece, s, side)
            if app.guard_rails and not isinstance(piece, Straight):
                _guard_rail(b, piece, s, side * (w + _RAIL_IN_M), side, app.rail_color)
            if app.edge_lines:
                edge = side * (w - _EDGE_LINE_IN_M)
                _flat_strip(b, piece, s, [edge - _LINE_W / 2, edge + _LINE_W / 2], MARK_Z,
                            app.marking_color, PRIO_MARK)
        for a, c in dashes:
            lo, hi = max(a, offset), min(c, offset + L)
            if hi - lo > 0.05:
                _flat_strip(b, piece, sample_s(piece, lo - offset, hi - offset),
                            [-_LINE_W / 2, _LINE_W / 2], MARK_Z, app.centre_line, PRIO_MARK)
        offset += L
    _stop_lines(b, ctx, road)


def _guard_rail(b: MeshBuilder, piece: Piece, s: np.ndarray, lat: float, side: float,
                col) -> None:
    """A steel guard rail along a bend (CARLA's towns line their curves with them): a
    band on posts, facing the road and away from it."""
    for facing in (-side, side):
        _wall_strip(b, piece, s, lat, _RAIL_Z[0], _RAIL_Z[1], facing, col, PRIO_PROP)
    n = max(2, int(math.ceil(piece.length / _RAIL_POST_M)) + 1)
    sp = np.linspace(0.0, piece.length, n)
    xy = piece_xy(piece, sp, lat + side * 0.08)
    yaw = np.array([piece.heading_at(float(v)) for v in sp])
    boxes(b, xy[:, 0], xy[:, 1], yaw, 0.1, 0.1, SIDEWALK_Z, _RAIL_Z[1] - 0.05,
          np.asarray(col) * 0.8, lod=NEAR)


def _sidewalk(b: MeshBuilder, ctx: BuildContext, piece: Piece, s: np.ndarray, side: float) -> None:
    """The sidewalk along one side of a piece, its concrete mottled by noise."""
    w = ctx.w
    lats = np.array([side * (w + _CURB_STONE_M), side * (w + ctx.sw)])
    xy = piece_xy(piece, s[None, :], lats[:, None])
    tint = 1 + ctx.k * (0.04 * ctx.noise(ctx.n_mid, xy) + 0.03 * ctx.noise(ctx.n_fine, xy))
    col = np.asarray(ctx.app.sidewalk_color) * tint[..., None]
    pos = np.concatenate([xy.reshape(-1, 2), np.full((xy.size // 2, 1), SIDEWALK_Z)], 1)
    b.add(pos, (0.0, 0.0, 1.0), col.reshape(-1, 3), grid_tris(2, len(s)), PRIO_ROAD)


def _dash_intervals(length: float) -> list[tuple[float, float]]:
    """The centre line as road-s intervals: solid near both junctions, dashed in between,
    with the dash pattern centred so it reads the same from both ends."""
    solid = _SOLID_NEAR_JUNCTION_M
    if length < 2 * solid + 2 * _DASH_M:
        return [(0.0, length)]
    middle = length - 2 * solid
    period = _DASH_M + _GAP_M
    n = int((middle - _GAP_M) // period)
    lead = (middle - (n * period + _GAP_M)) / 2 + _GAP_M
    out = [(0.0, solid)]
    for k in range(n):
        a = solid + lead + k * period
        out.append((a, a + _DASH_M))
    out.append((length - solid, length))
    return out


def _stop_lines(b: MeshBuilder, ctx: BuildContext, road: Road) -> None:
    """A stop line across the lane that enters the junction at either end of the road."""
    town = ctx.town
    lanes = [ln for ln in town.lanes if ln.element == road.id]
    for at_start in (True, False):
        jid = road.start if at_start else road.end
        if jid not in town.junction_by_id or not lanes:
            continue
        piece = road.pieces[0] if at_start else road.pieces[-1]
        s_end = 0.0 if at_start else piece.length
        here = np.array(piece.point_at(s_end))
        # The entering lane is the one that ends here; its side is the town's traffic side
        # (a mirrored town drives on the left).
        ends = np.array([ln.piece.point_at(ln.length) for ln in lanes])
        ln_end = ends[np.argmin(np.linalg.norm(ends - here, axis=1))]
        left = piece_left(piece, np.array([s_end]))[0]
        side = 1.0 if float(np.dot(ln_end - here, left)) > 0 else -1.0
        a, c = (0.4, 0.9) if at_start else (piece.length - 0.9, piece.length - 0.4)
        lat = sorted((side * 0.1, side * (ctx.w - _EDGE_LINE_IN_M + _LINE_W / 2)))
        _flat_strip(b, piece, np.array([a, c]), lat, MARK_Z + 0.002, ctx.app.marking_color,
                    PRIO_MARK)


# ---- junctions ------------------------------------------------------------------------------


def _junction(b: MeshBuilder, ctx: BuildContext, j: Junction) -> None:
    """Asphalt fan to a curb loop: rounded between perpendicular arms, straight across the
    closed side of the T; curb, curb stone, sidewalk and its outer face follow the loop."""
    app, w, sw, J = ctx.app, ctx.w, ctx.sw, j.half_size
    c = np.array(j.center)
    arms = sorted(j.arms, key=lambda a: math.atan2(a.direction[1], a.direction[0]))
    loop: list[np.ndarray] = []
    curbs: list[tuple[np.ndarray, np.ndarray]] = []  # curb polylines and outward normals
    for k, a in enumerate(arms):
        nb = arms[(k + 1) % len(arms)]
        ua, ub = np.array(a.direction), np.array(nb.direction)
        na, nbn = np.array([-ua[1], ua[0]]), np.array([-ub[1], ub[0]])
        mr_a, ml_a = c + J * ua - w * na, c + J * ua + w * na
        mr_b = c + J * ub - w * nbn
        loop += [mr_a, ml_a]
        delta = (math.atan2(ub[1], ub[0]) - math.atan2(ua[1], ua[0])) % (2 * math.pi)
        if len(arms) > 1 and abs(delta - math.pi / 2) < 0.05:
            centre = c + J * ua + J * ub
            r = J - w
            p0 = math.atan2(ml_a[1] - centre[1], ml_a[0] - centre[0])
            p1 = math.atan2(mr_b[1] - centre[1], mr_b[0] - centre[0])
            dp = (p1 - p0 + math.pi) % (2 * math.pi) - math.pi
            ph = p0 + dp * np.linspace(0, 1, 7)
            pts = centre + r * np.stack([np.cos(ph), np.sin(ph)], 1)
            nrm = (centre - pts) / r
        else:
            t = np.linspace(0, 1, max(2, int(np.linalg.norm(mr_b - ml_a) / 7) + 1))[:, None]
            pts = ml_a + t * (mr_b - ml_a)
            d = (mr_b - ml_a) / np.linalg.norm(mr_b - ml_a)
            out = np.array([d[1], -d[0]])
            if np.dot(out, pts[len(pts) // 2] - c) < 0:
                out = -out
            nrm = np.tile(out, (len(pts), 1))
        loop += list(pts[1:-1])
        curbs.append((pts, nrm))
    ring = np.array(loop)
    xy = np.vstack([c, ring])
    m = len(ring)
    i = np.arange(m)
    tris = np.stack([np.zeros(m, dtype=int), 1 + i, 1 + (i + 1) % m], 1)
    b.add(np.column_stack([xy, np.full(len(xy), ROAD_Z)]), (0.0, 0.0, 1.0),
          _asphalt_color(ctx, xy), tris, PRIO_ROAD)
    for pts, nrm in curbs:
        _loop_band(b, pts, nrm, 0.0, 0.0, ROAD_Z, SIDEWALK_Z, app.curb_color, -1.0)
        _loop_band(b, pts, nrm, 0.0, _CURB_STONE_M, SIDEWALK_Z, SIDEWALK_Z, app.curb_color, 0.0)
        walk = np.concatenate([pts + _CURB_STONE_M * nrm, pts + sw * nrm])
        tint = 1 + ctx.k * 0.03 * ctx.noise(ctx.n_mid, walk)
        _loop_band(b, pts, nrm, _CURB_STONE_M, sw, SIDEWALK_Z, SIDEWALK_Z,
                   np.asarray(app.sidewalk_color) * tint[:, None], 0.0)


def _loop_band(b: MeshBuilder, pts: np.ndarray, nrm: np.ndarray, d0: float, d1: float,
               z0: float, z1: float, col, facing: float) -> None:
    """A band between offsets d0 and d1 of a polyline: flat (facing 0) or vertical, facing
    along (+1) or against (-1) its outward normals."""
    n = len(pts)
    xy = np.concatenate([pts + d0 * nrm, pts + d1 * nrm])
    pos = np.column_stack([xy, np.r_[np.full(n, z0), np.full(n, z1)]])
    if facing == 0.0:
        normal = np.array([0.0, 0.0, 1.0])
    else:
        normal = np.column_stack([np.concatenate([nrm, nrm]) * facing, np.zeros(2 * n)])
    b.add(pos, normal, col, grid_tris(2, n), PRIO_ROAD)


# ---- ground ---------------------------------------------------------------------------------


def _axis_lines(lo: float, hi: float, margin: float) -> np.ndarray:
    """Grid lines: every GRASS_CELL_M over [lo, hi] (plus 40 m), coarser further out."""
    g = GRASS_CELL_M
    a, z = math.floor((lo - 40.0) / g) * g, math.ceil((hi + 40.0) / g) * g
    inner = np.arange(a, z + g / 2, g)
    out_lo, out_hi = [], []
    step, x = 2 * g, a
    while x > lo - margin:
        x -= step
        out_lo.append(x)
        step = min(step * 1.5, 60.0)
    step, x = 2 * g, z
    while x < hi + margin:
        x += step
        out_hi.append(x)
        step = min(step * 1.5, 60.0)
    return np.concatenate([out_lo[::-1], inner, out_hi])


def _ground(b: MeshBuilder, ctx: BuildContext) -> None:
    """A grass grid under the whole town and past the far plane around it: fine inside the
    town, coarser outside. It is laid out in mirror-canonical x, so a mirrored town gets
    the mirrored grid."""
    xmin, ymin, xmax, ymax = ctx.town.bounds()
    if ctx.mx < 0:
        xmin, xmax = -xmax, -xmin
    us = _axis_lines(xmin, xmax, GROUND_MARGIN_M)
    vs = _axis_lines(ymin, ymax, GROUND_MARGIN_M)
    uu, vv = np.meshgrid(us, vs)
    xy = np.column_stack([ctx.mx * uu.ravel(), vv.ravel()])
    k = ctx.k
    patch = ctx.noise(ctx.n_big, xy)
    mid = ctx.noise(ctx.n_mid, xy)
    base = np.asarray(ctx.app.grass_color)
    col = base[None, :] * (1 + k * (0.10 * patch + 0.07 * mid))[:, None]
    col[:, 0] *= 1 + k * 0.08 * patch  # drier patches are yellower
    col[:, 2] *= 1 - k * 0.06 * patch
    pos = np.column_stack([xy, np.full(len(xy), GRASS_Z)])
    b.add(pos, (0.0, 0.0, 1.0), np.clip(col, 0, 1), grid_tris(len(vs), len(us)), PRIO_GRASS)

