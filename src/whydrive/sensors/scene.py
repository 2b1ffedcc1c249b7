"""The camera's triangle mesh of a town, built once from the same geometry the env drives on.

Roads become asphalt strips with their markings (dashed centre line, solid edge lines,
stop lines at the junction approaches), curbs and raised sidewalks; junctions a fan of
asphalt bounded by rounded curbs; the ground a grid of grass; props their low-poly shapes.
Extra scenery (trees and bushes in the blocks, a tree line around the town) comes from the
seed and `Appearance.prop_density`, clear of every road and prop.

Why it is built this way (llvmpipe, the CPU rasteriser, is the target):

* Lighting is static (one sun), so it is baked into vertex colours here; the camera's
  shaders only add haze per vertex. Surface texture is vertex-colour noise
  (`whydrive.sensors.noise`), so surfaces are tessellated every few metres, which also keeps
  per-vertex haze smooth.
* The mesh is cut into square chunks (`CHUNK_M`) and its triangles sorted by chunk, so the
  camera culls chunks against the view frustum on the CPU: llvmpipe's geometry stage is
  single-threaded, and drawing only what is in view is the largest saving. Each chunk holds
  its NEAR-only shapes (single windows, detailed trees, bushes, lamp heads, numerals), then
  the shapes drawn at every distance, then FAR-only stand-ins (rows of windows as bands,
  coarse trees without trunks, which would be thinner than a pixel); a near chunk draws the
  first two runs, a far one the last two (`SceneMesh.chunk_near_count`, `chunk_far_first`).
  Within each run props come first and the ground last, so that the depth test rejects
  hidden ground early; the camera draws chunks nearest first.
* Markings float `MARK_Z` above the asphalt and the grass lies below it; with the camera's
  near plane that keeps depth precision far from z-fighting, out to the far plane.

Mirroring: with `Appearance.mirror_x` the noise and the scenery's random placement are taken
at mirrored x, so `town.mirrored()` with `appearance.mirrored()` builds the mirror image of
this mesh (every shape is symmetric about its own axis; windings are fixed per triangle).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from whydrive.sensors.appearance import RGB, Appearance
from whydrive.sensors.noise import NoiseField
from whydrive.world.geometry import Piece, Straight
from whydrive.world.town import Junction, Prop, Road, Town

CHUNK_M = 40.0
"""Side of the square chunks culled against the view frustum."""
ROAD_Z = 0.0
SIDEWALK_Z = 0.15
GRASS_Z = -0.05
MARK_Z = 0.012
GRASS_CELL_M = 15.0
GROUND_MARGIN_M = 320.0
"""Grass reaches this far beyond the town, past the far plane, so the horizon is never bare."""

# Draw order inside a chunk: occluders first, the ground last.
PRIO_PROP, PRIO_MARK, PRIO_ROAD, PRIO_GRASS = range(4)
BOTH, NEAR, FAR = 0, 1, 2
"""Level of detail of a triangle: NEAR ones are drawn only in chunks closer than the
camera's LOD distance, FAR ones only beyond it (a simpler stand-in for a NEAR shape, in the
same chunk: both are placed by the object's anchor), BOTH always."""
_LOD_RANK = {NEAR: 0, BOTH: 1, FAR: 2}

_CURB_STONE_M = 0.25
_EDGE_LINE_IN_M = 0.3  # edge line centre, inside the curb
_LINE_W = 0.15
_DASH_M, _GAP_M = 3.0, 5.0
_SOLID_NEAR_JUNCTION_M = 12.0
_GLASS = (0.20, 0.25, 0.33)


@dataclass(frozen=True)
class SceneMesh:
    """An indexed triangle mesh sorted by chunk, with each chunk's index range and box."""

    vertices: np.ndarray
    """(n, 6) float32: position, lit colour."""
    indices: np.ndarray
    """(3 m,) uint32, triangles sorted by chunk."""
    chunk_first: np.ndarray
    """(k,) first index of each chunk in `indices`."""
    chunk_count: np.ndarray
    """(k,) number of indices of each chunk."""
    chunk_near_count: np.ndarray
    """(k,) indices drawn in a near chunk: its NEAR then BOTH triangles, from `chunk_first`."""
    chunk_far_first: np.ndarray
    """(k,) first index drawn in a far chunk: its BOTH then FAR triangles, to the end."""
    chunk_min: np.ndarray
    """(k, 3) lower corner of each chunk's bounding box."""
    chunk_max: np.ndarray
    """(k, 3) upper corner."""

    @property
    def n_triangles(self) -> int:
        return len(self.indices) // 3


def sun_light(app: Appearance, normals: np.ndarray) -> np.ndarray:
    """Light (n, 3) falling on surfaces with these unit normals: direct sun (Lambert) plus
    a sky/ground hemisphere ambient."""
    sun = np.asarray(app.sun_direction)
    diffuse = np.maximum(normals @ sun, 0.0)[:, None]
    up = (0.5 + 0.5 * normals[:, 2])[:, None]
    ground, sky = np.asarray(app.ground_light), np.asarray(app.sky_light)
    return diffuse * np.asarray(app.sun_color) + ground + (sky - ground) * up


class MeshBuilder:
    """Collects triangle batches; `build` lights them, fixes their winding and sorts them
    into chunks."""

    def __init__(self) -> None:
        self._pos: list[np.ndarray] = []
        self._nrm: list[np.ndarray] = []
        self._col: list[np.ndarray] = []
        self._emit: list[np.ndarray] = []
        self._tris: list[np.ndarray] = []
        self._key: list[np.ndarray] = []
        self._anchor: list[np.ndarray] = []
        self._n = 0

    def add(self, pos: np.ndarray, nrm, col, tris, prio: int, lod: int = BOTH,
            emissive: bool = False, anchor: np.ndarray | None = None) -> None:
        """Add vertices (position, normal and albedo per vertex, or one normal/albedo for
        all) and triangles indexing them. Windings are fixed later to face the normals.

        A triangle goes to the chunk of its centroid, or of its first vertex's `anchor`
        (per vertex (n, 2), or one point): LOD variants of an object share an anchor."""
        pos = np.asarray(pos, dtype=np.float64).reshape(-1, 3)
        n = len(pos)
        self._anchor.append(np.full((n, 2), np.nan) if anchor is None else np.broadcast_to(
            np.asarray(anchor, dtype=np.float64), (n, 2)))
        self._pos.append(pos)
        self._nrm.append(np.broadcast_to(np.asarray(nrm, dtype=np.float64), (n, 3)))
        self._col.append(np.broadcast_to(np.asarray(col, dtype=np.float64), (n, 3)))
        self._emit.append(np.full(n, emissive))
        tris = np.asarray(tris, dtype=np.int64).reshape(-1, 3)
        self._tris.append(tris + self._n)
        # Sort key inside a chunk: NEAR, BOTH, FAR, each by priority.
        self._key.append(np.full(len(tris), 8 * _LOD_RANK[lod] + prio, dtype=np.int8))
        self._n += n

    def build(self, app: Appearance, chunk_m: float = CHUNK_M) -> SceneMesh:
        p = np.concatenate(self._pos)
        nrm = np.concatenate(self._nrm)
        nrm = nrm / np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
        albedo = np.concatenate(self._col)
        emit = np.concatenate(self._emit)
        col = np.where(emit[:, None], albedo, albedo * sun_light(app, nrm))
        tris = np.concatenate(self._tris)
        key = np.concatenate(self._key)
        a, b, c = p[tris[:, 0]], p[tris[:, 1]], p[tris[:, 2]]
        g = np.cross(b - a, c - a)
        keep = np.linalg.norm(g, axis=1) > 1e-9
        tris, key, g = tris[keep], key[keep], g[keep]
        # Wind every triangle counter-clockwise as seen from the side its normal points to.
        ref = nrm[tris[:, 0]] + nrm[tris[:, 1]] + nrm[tris[:, 2]]
        flip = np.einsum("ij,ij->i", g, ref) < 0
        tris[flip] = tris[flip][:, [0, 2, 1]]
        centroid = p[tris].mean(axis=1)[:, :2]
        anchor = np.concatenate(self._anchor)[tris[:, 0]]
        centroid = np.where(np.isnan(anchor), centroid, anchor)
        cx = np.floor(centroid[:, 0] / chunk_m).astype(np.int64)
        cy = np.floor(centroid[:, 1] / chunk_m).astype(np.int64)
        chunk = (cx - cx.min()) * (cy.max() - cy.min() + 1) + (cy - cy.min())
        order = np.lexsort((key, chunk))
        tris, key, chunk = tris[order], key[order], chunk[order]
        starts = np.flatnonzero(np.r_[True, chunk[1:] != chunk[:-1]])
        counts = np.diff(np.r_[starts, len(chunk)])
        n_near = np.add.reduceat((key < 8).astype(np.int64), starts)
        n_far = np.add.reduceat((key >= 16).astype(np.int64), starts)
        tp = p[tris]
        lo = np.minimum.reduceat(tp.min(axis=1), starts, axis=0)
        hi = np.maximum.reduceat(tp.max(axis=1), starts, axis=0)
        verts = np.column_stack([p, col]).astype(np.float32)
        return SceneMesh(verts, tris.reshape(-1).astype(np.uint32), starts * 3, counts * 3,
                         (counts - n_far) * 3, (starts + n_near) * 3, lo, hi)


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


def _grid_tris(rows: int, cols: int) -> np.ndarray:
    """Two triangles per cell of a rows x cols vertex grid (row-major)."""
    idx = np.arange(rows * cols).reshape(rows, cols)
    a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
    c, d = idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    return np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])


# ---- the scene ------------------------------------------------------------------------------


class _Ctx:
    """What every builder needs: the town, the appearance, the mirror sign, noise, RNGs."""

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


def build_scene(town: Town, appearance: Appearance, seed: int = 0,
                chunk_m: float | None = None) -> SceneMesh:
    """The whole town as one chunked mesh lit for `appearance` (chunks of `chunk_m`,
    default `CHUNK_M`)."""
    ctx = _Ctx(town, appearance, seed)
    b = MeshBuilder()
    for road in town.roads:
        _road(b, ctx, road)
    for j in town.junctions:
        _junction(b, ctx, j)
    _ground(b, ctx)
    road_pts = _road_samples(town)
    _props(b, ctx, road_pts)
    _scenery(b, ctx, road_pts)
    return b.build(appearance, CHUNK_M if chunk_m is None else chunk_m)


# ---- roads ----------------------------------------------------------------------------------


def _asphalt_color(ctx: _Ctx, xy: np.ndarray) -> np.ndarray:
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
        b.add(pos, (0.0, 0.0, 1.0), col, _grid_tris(len(lats), len(s)), prio, lod)
    return xy


def _wall_strip(b: MeshBuilder, piece: Piece, s: np.ndarray, lat: float, z0: float, z1: float,
                facing: float, col, prio: int, lod: int = BOTH) -> None:
    """A vertical face along a piece at `lat`, facing left (facing=+1) or right (-1)."""
    xy = piece_xy(piece, s, lat)
    n = len(s)
    pos = np.column_stack([np.concatenate([xy, xy]), np.r_[np.full(n, z0), np.full(n, z1)]])
    nrm = np.column_stack([np.concatenate([piece_left(piece, s)] * 2) * facing, np.zeros(2 * n)])
    b.add(pos, nrm, col, _grid_tris(2, n), prio, lod)


def _road(b: MeshBuilder, ctx: _Ctx, road: Road) -> None:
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
        b.add(pos, (0.0, 0.0, 1.0), col.reshape(-1, 3), _grid_tris(len(lats), len(s)), PRIO_ROAD)
        for side in (1.0, -1.0):
            # The curb's face is 15 cm tall: less than a pixel from LOD_M away.
            _wall_strip(b, piece, s, side * w, ROAD_Z, SIDEWALK_Z, -side, app.curb_color,
                        PRIO_ROAD, NEAR)
            _flat_strip(b, piece, s, [side * w, side * (w + _CURB_STONE_M)], SIDEWALK_Z,
                        app.curb_color, PRIO_ROAD)
            # (No face down to the grass at the sidewalk's outer edge: it faces away from
            # every road, so the camera never sees it.)
            _sidewalk(b, ctx, piece, s, side)
            edge = side * (w - _EDGE_LINE_IN_M)
            _flat_strip(b, piece, s, [edge - _LINE_W / 2, edge + _LINE_W / 2], MARK_Z,
                        app.marking_color, PRIO_MARK)
        for a, c in dashes:
            lo, hi = max(a, offset), min(c, offset + L)
            if hi - lo > 0.05:
                _flat_strip(b, piece, sample_s(piece, lo - offset, hi - offset),
                            [-_LINE_W / 2, _LINE_W / 2], MARK_Z, app.marking_color, PRIO_MARK)
        offset += L
    _stop_lines(b, ctx, road)


def _sidewalk(b: MeshBuilder, ctx: _Ctx, piece: Piece, s: np.ndarray, side: float) -> None:
    """The sidewalk along one side of a piece, its concrete mottled by noise."""
    w = ctx.w
    lats = np.array([side * (w + _CURB_STONE_M), side * (w + ctx.sw)])
    xy = piece_xy(piece, s[None, :], lats[:, None])
    tint = 1 + ctx.k * (0.04 * ctx.noise(ctx.n_mid, xy) + 0.03 * ctx.noise(ctx.n_fine, xy))
    col = np.asarray(ctx.app.sidewalk_color) * tint[..., None]
    pos = np.concatenate([xy.reshape(-1, 2), np.full((xy.size // 2, 1), SIDEWALK_Z)], 1)
    b.add(pos, (0.0, 0.0, 1.0), col.reshape(-1, 3), _grid_tris(2, len(s)), PRIO_ROAD)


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


def _stop_lines(b: MeshBuilder, ctx: _Ctx, road: Road) -> None:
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


def _junction(b: MeshBuilder, ctx: _Ctx, j: Junction) -> None:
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
    b.add(pos, normal, col, _grid_tris(2, n), PRIO_ROAD)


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


def _ground(b: MeshBuilder, ctx: _Ctx) -> None:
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
    b.add(pos, (0.0, 0.0, 1.0), np.clip(col, 0, 1), _grid_tris(len(vs), len(us)), PRIO_GRASS)


# ---- shape templates ------------------------------------------------------------------------


def _ellipsoid_template(sides: int, rings: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A unit sphere as a latitude-longitude mesh: vertices, normals, triangles."""
    th = np.linspace(0, math.pi, rings + 1)
    ph = np.linspace(0, 2 * math.pi, sides + 1)
    tt, pp = np.meshgrid(th, ph, indexing="ij")
    unit = np.stack([np.sin(tt) * np.cos(pp), np.sin(tt) * np.sin(pp), np.cos(tt)], -1)
    unit = unit.reshape(-1, 3)
    return unit, unit.copy(), _grid_tris(rings + 1, sides + 1)


def _prism_template(sides: int, top_ratio: float = 1.0, cap: bool = True
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A unit n-gon prism (radius 1, z 0..1; a cone or frustum with top_ratio < 1). Its
    vertices lie at angles 2 pi k / n: with n even the shape is symmetric about the y axis,
    so it mirrors onto itself."""
    if sides % 2:
        raise ValueError(f"prism sides must be even to mirror onto itself, got {sides}")
    ang = np.linspace(0, 2 * math.pi, sides + 1)
    ca, sa = np.cos(ang), np.sin(ang)
    n = sides + 1
    pos = np.column_stack([np.r_[ca, top_ratio * ca], np.r_[sa, top_ratio * sa],
                           np.r_[np.zeros(n), np.ones(n)]])
    side_n = np.column_stack([ca, sa, np.full(n, 1.0 - top_ratio)])
    nrm = np.vstack([side_n, side_n])
    tris = _grid_tris(2, n)
    if cap and top_ratio > 0:
        top = np.column_stack([top_ratio * ca[:-1], top_ratio * sa[:-1], np.ones(sides)])
        fan = np.stack([np.zeros(sides - 2, int), np.arange(1, sides - 1),
                        np.arange(2, sides)], 1) + len(pos)
        pos = np.vstack([pos, top])
        nrm = np.vstack([nrm, np.tile([0.0, 0.0, 1.0], (sides, 1))])
        tris = np.vstack([tris, fan])
    return pos, nrm, tris


_TEMPLATES = {
    "crown": _ellipsoid_template(8, 4),
    "crown_low": _ellipsoid_template(6, 3),
    "trunk": _prism_template(6, 1.0, cap=False),
    "trunk_low": _prism_template(4, 1.0, cap=False),
    "pole": _prism_template(6, 1.0, cap=False),  # tops are above the camera
    "frustum": _prism_template(6, 0.45, cap=False),  # its top is inside the cone above it
    "cone": _prism_template(6, 0.0),
}


def instances(b: MeshBuilder, template: str, scale: np.ndarray, offset: np.ndarray,
              col: np.ndarray, prio: int = PRIO_PROP, lod: int = BOTH,
              shade_bottom: float = 1.0, ctx: _Ctx | None = None, leaf_noise: float = 0.0
              ) -> None:
    """Many copies of a template, each scaled (N, 3) and moved (N, 3), in one batch, each
    anchored at its offset. Normals follow the scaling (inverse transpose); `shade_bottom`
    darkens the underside (leaves shadow each other); `leaf_noise` varies the colour."""
    tp, tn, tt = _TEMPLATES[template]
    scale = np.asarray(scale, dtype=np.float64).reshape(-1, 3)
    offset = np.asarray(offset, dtype=np.float64).reshape(-1, 3)
    n = len(scale)
    if n == 0:
        return
    pos = tp[None] * scale[:, None] + offset[:, None]
    nrm = tn[None] / scale[:, None]
    nrm /= np.maximum(np.linalg.norm(nrm, axis=-1, keepdims=True), 1e-12)
    shade = shade_bottom + (1 - shade_bottom) * (tp[:, 2] - tp[:, 2].min()) / max(
        np.ptp(tp[:, 2]), 1e-9)
    cols = np.asarray(col, dtype=np.float64).reshape(-1, 3)[:, None, :] * shade[None, :, None]
    if leaf_noise and ctx is not None:
        # Noise at (1.7 x, 1.7 y + z): it mirrors with x, as `ctx.noise` needs.
        at = np.stack([1.7 * pos[..., 0], 1.7 * pos[..., 1] + pos[..., 2]], -1)
        cols = cols * (1 + leaf_noise * ctx.k * ctx.noise(ctx.n_fine, at))[..., None]
    tris = (np.arange(n)[:, None, None] * len(tp) + tt[None]).reshape(-1, 3)
    anchor = np.repeat(offset[:, :2], len(tp), axis=0)
    b.add(pos.reshape(-1, 3), nrm.reshape(-1, 3), np.clip(cols, 0, 1).reshape(-1, 3), tris,
          prio, lod, anchor=anchor)


def boxes(b: MeshBuilder, x, y, yaw, length, width, z0, z1, col, top_col=None,
          ao: float = 0.8, prio: int = PRIO_PROP, lod: int = BOTH, top: bool = True) -> None:
    """Oriented boxes without bottoms, one batch, each anchored at its centre; `ao` darkens
    the walls' feet. Boxes wholly above the camera can leave out their tops (`top=False`)."""
    x, y, yaw, length, width, z0, z1 = np.broadcast_arrays(
        *(np.asarray(v, dtype=np.float64).reshape(-1) for v in (x, y, yaw, length, width, z0, z1)))
    n = len(x)
    col = np.broadcast_to(np.asarray(col, dtype=np.float64), (n, 3))
    top_col = col if top_col is None else np.broadcast_to(np.asarray(top_col, float), (n, 3))
    hl, hw = length / 2, width / 2
    lx = np.stack([hl, hl, -hl, -hl], 1)  # counter-clockwise corners
    ly = np.stack([-hw, hw, hw, -hw], 1)
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    cx = x[:, None] + c * lx - s * ly  # (n, 4)
    cy = y[:, None] + s * lx + c * ly
    nx_, ny_ = np.roll(cx, -1, 1), np.roll(cy, -1, 1)
    # Walls: corners k, k+1 at the foot, then k+1, k at the top.
    wx = np.stack([cx, nx_, nx_, cx], 2)  # (n, 4 walls, 4)
    wy = np.stack([cy, ny_, ny_, cy], 2)
    wz = np.stack([z0, z0, z1, z1], 1)[:, None, :].repeat(4, 1)
    ex, ey = nx_ - cx, ny_ - cy
    ln = np.maximum(np.hypot(ex, ey), 1e-12)
    wn = np.stack([ey / ln, -ex / ln, np.zeros_like(ln)], -1)  # right of a ccw edge: outward
    wall_pos = np.stack([wx, wy, wz], -1).reshape(n, 16, 3)
    wall_nrm = np.repeat(wn, 4, axis=1)
    foot = np.array([ao, ao, 1.0, 1.0])
    wall_col = (col[:, None, None, :] * foot[None, None, :, None]).repeat(4, 1).reshape(n, 16, 3)
    top_pos = np.stack([cx, cy, np.repeat(z1[:, None], 4, 1)], -1)
    pos = np.concatenate([wall_pos, top_pos], 1)
    nrm = np.concatenate([wall_nrm, np.tile([0.0, 0.0, 1.0], (n, 4, 1))], 1)
    cols = np.concatenate([wall_col, np.repeat(top_col[:, None, :], 4, 1)], 1)
    nf = 5 if top else 4
    pos, nrm, cols = pos[:, :4 * nf], nrm[:, :4 * nf], cols[:, :4 * nf]
    faces = np.arange(nf)[:, None, None] * 4 + np.array([[0, 1, 2], [0, 2, 3]])[None]
    tris = (np.arange(n)[:, None, None, None] * 4 * nf + faces[None]).reshape(-1, 3)
    anchor = np.repeat(np.column_stack([x, y]), 4 * nf, axis=0)
    b.add(pos.reshape(-1, 3), nrm.reshape(-1, 3), cols.reshape(-1, 3), tris, prio, lod,
          anchor=anchor)


def quads(b: MeshBuilder, corners: np.ndarray, normals: np.ndarray, col, prio: int = PRIO_PROP,
          lod: int = BOTH, emissive: bool = False, anchor: np.ndarray | None = None) -> None:
    """Flat quads (n, 4, 3) with one normal (n, 3) each."""
    n = len(corners)
    if n == 0:
        return
    tris = (np.arange(n)[:, None, None] * 4 + np.array([[0, 1, 2], [0, 2, 3]])[None]).reshape(-1, 3)
    col = np.broadcast_to(np.asarray(col, dtype=np.float64).reshape(-1, 1, 3), (n, 4, 3))
    b.add(corners.reshape(-1, 3), np.repeat(normals, 4, axis=0), col.reshape(-1, 3), tris, prio,
          lod, emissive, anchor)


def disc(b: MeshBuilder, centre: np.ndarray, normal: np.ndarray, r_in: float, r_out: float,
         col, sides: int = 12, lod: int = BOTH, emissive: bool = False) -> None:
    """A vertical disc (r_in 0) or ring facing horizontal `normal` (a sign, a lamp),
    anchored at its centre. Its vertices are symmetric about the vertical, so it mirrors
    onto itself."""
    n = normal / np.linalg.norm(normal)
    side = np.array([-n[1], n[0], 0.0])
    ang = np.linspace(0, 2 * math.pi, sides + 1)[:-1] + math.pi / 2
    ring = np.cos(ang)[:, None] * side + np.sin(ang)[:, None] * np.array([0.0, 0.0, 1.0])
    if r_in <= 0:
        fan = np.stack([np.zeros(sides - 2, int), np.arange(1, sides - 1), np.arange(2, sides)], 1)
        b.add(centre + r_out * ring, n, col, fan, PRIO_PROP, lod, emissive, centre[:2])
        return
    i = np.arange(sides)
    j = (i + 1) % sides
    tris = np.concatenate([np.stack([i, j, sides + j], 1), np.stack([i, sides + j, sides + i], 1)])
    b.add(np.vstack([centre + r_in * ring, centre + r_out * ring]), n, col, tris, PRIO_PROP, lod,
          emissive, centre[:2])


# ---- props ----------------------------------------------------------------------------------


def _road_samples(town: Town) -> np.ndarray:
    """Road centre-line points every 2 m and junction centres, for distances to the road."""
    pts = [piece_xy(p, sample_s(p, 0.0, p.length, 2.0, 2.0)) for r in town.roads for p in r.pieces]
    pts += [np.array([j.center]) for j in town.junctions]
    return np.concatenate(pts)


def _props(b: MeshBuilder, ctx: _Ctx, road_pts: np.ndarray) -> None:
    trees: list[tuple] = []
    for i, p in enumerate(ctx.town.props):
        rng = ctx.rng(i, 1)
        facing = np.array([-math.cos(p.yaw), -math.sin(p.yaw), 0.0])  # to approaching cars
        if p.kind == "building":
            _building(b, ctx, rng, p)
        elif p.kind == "tree":
            trees.append((p.x, p.y, p.height, float(rng.uniform()), int(rng.integers(2**31))))
        elif p.kind == "pole":
            _street_lamp(b, ctx, p, road_pts)
        elif p.kind == "traffic_light":
            _traffic_light(b, ctx, p, facing)
        elif p.kind == "speed_sign":
            _speed_sign(b, ctx, p, facing)
        elif p.kind == "fence":
            _fence(b, ctx, p)
    if trees:
        x, y, h, kind, seeds = (np.array(v) for v in zip(*trees, strict=True))
        _trees(b, ctx, x, y, h, kind < 0.25, np.zeros(len(x), bool), seeds, low=False)


def _building(b: MeshBuilder, ctx: _Ctx, rng: np.random.Generator, p: Prop) -> None:
    """A box with a parapet and windows fitted whole and centred on each wall (rows of
    single windows, or ribbon windows), shop windows on some ground floors."""
    app = ctx.app
    col = ctx.jitter(rng, app.building_colors[int(rng.integers(len(app.building_colors)))], 1.5)
    roof = ctx.jitter(rng, app.roof_colors[int(rng.integers(len(app.roof_colors)))])
    floor_h = float(rng.uniform(2.9, 3.6))
    bay = float(rng.uniform(2.4, 3.8))
    ribbon = rng.uniform() < 0.25
    shops = rng.uniform() < 0.4
    win_w = float(rng.uniform(0.9, 1.5))
    win_h = float(rng.uniform(1.2, 1.7))
    glass = np.asarray(_GLASS) * (1 + 0.15 * rng.uniform(-1, 1))
    boxes(b, p.x, p.y, p.yaw, p.length, p.width, 0.0, p.height, col, roof, lod=NEAR)
    boxes(b, p.x, p.y, p.yaw, p.length + 0.3, p.width + 0.3, p.height - 0.35, p.height + 0.15,
          col * 0.85, roof * 0.9, ao=1.0, lod=NEAR)
    # Far away the parapet ledge is a pixel or two: one box to the same height.
    boxes(b, p.x, p.y, p.yaw, p.length, p.width, 0.0, p.height + 0.15, col, roof * 0.9, lod=FAR)
    floors = max(1, int((p.height - 0.6) // floor_h))
    c, s = math.cos(p.yaw), math.sin(p.yaw)
    f, left = np.array([c, s]), np.array([-s, c])
    hl, hw = p.length / 2, p.width / 2
    near: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    far: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    for centre_l, tangent, normal, seg in (
            (hl * f, left, f, p.width), (hw * left, -f, left, p.length),
            (-hl * f, -left, -f, p.width), (-hw * left, f, -left, p.length)):
        if seg < 1.5:
            continue
        base = np.array([p.x, p.y]) + centre_l
        nb = max(1, round(seg / bay))
        bw = seg / nb
        if ribbon:
            us = np.array([[-seg / 2 + 0.6, seg / 2 - 0.6]])
        else:
            mid = -seg / 2 + bw * (np.arange(nb) + 0.5)
            half = min(win_w, 0.8 * bw) / 2
            us = np.stack([mid - half, mid + half], 1)
        n3 = np.array([normal[0], normal[1], 0.0])
        for fl in range(floors):
            shop = fl == 0 and shops
            if shop:
                z = (0.35, min(2.6, floor_h - 0.4))
                uu = np.stack([-seg / 2 + bw * np.arange(nb) + 0.3,
                               -seg / 2 + bw * (np.arange(nb) + 1) - 0.3], 1)
            else:
                z0 = fl * floor_h + 0.9
                z = (z0, min(z0 + win_h, p.height - 0.5))
                uu = us
            if z[1] - z[0] < 0.3:
                continue
            g = glass * (0.8 if shop else 1.0)
            near.append((_wall_quads(base + 0.05 * normal, tangent, uu, z),
                         np.tile(n3, (len(uu), 1)), np.tile(g, (len(uu), 1))))
            # Far away the row of windows becomes one band of the mean colour.
            band = np.array([[uu[0, 0], uu[-1, 1]]])
            cover = float((uu[:, 1] - uu[:, 0]).sum() / (band[0, 1] - band[0, 0]))
            # (Further out from the wall: depth precision is coarser far away.)
            far.append((_wall_quads(base + 0.12 * normal, tangent, band, z), n3[None],
                        (g * cover + col * (1 - cover))[None]))
    anchor = np.array([p.x, p.y])
    for lod, parts in ((NEAR, near), (FAR, far)):
        if parts:
            quads(b, *(np.concatenate(v) for v in zip(*parts, strict=True)), lod=lod,
                  anchor=anchor)


def _wall_quads(base: np.ndarray, tangent: np.ndarray, spans: np.ndarray,
                z: tuple[float, float]) -> np.ndarray:
    """Quads (n, 4, 3) on a wall: spans (n, 2) along `tangent` from `base`, from z[0] to z[1]."""
    a = base[None, :] + spans[:, :1] * tangent[None, :]
    c = base[None, :] + spans[:, 1:] * tangent[None, :]
    n = len(spans)
    lo, hi = np.full((n, 1), z[0]), np.full((n, 1), z[1])
    return np.stack([np.hstack([a, lo]), np.hstack([c, lo]), np.hstack([c, hi]),
                     np.hstack([a, hi])], 1)


def _trees(b: MeshBuilder, ctx: _Ctx, x: np.ndarray, y: np.ndarray, h: np.ndarray,
           conifer: np.ndarray, bush: np.ndarray, seeds: np.ndarray, low: bool) -> None:
    """Trees (round crowns or conifers) and bushes, batched: near the camera detailed
    crowns (coarse with `low`, for scenery) on trunks; far from it coarse crowns alone, as a
    trunk there is thinner than a pixel and would only flicker."""
    app = ctx.app
    rng = [np.random.default_rng(int(s)) for s in seeds]
    leaf = np.array([ctx.jitter(r, app.foliage_color, 2.0) for r in rng]).reshape(-1, 3)
    trunk = np.array([ctx.jitter(r, app.trunk_color) for r in rng]).reshape(-1, 3)
    wide = np.array([r.uniform(0.85, 1.15) for r in rng])
    bush_r = np.array([r.uniform(0.8, 1.6) for r in rng])
    variants = [("crown_low" if low else "crown", "trunk_low" if low else "trunk", NEAR),
                ("crown_low", None, FAR)]
    rd = ~conifer & ~bush
    for crown, trunk_t, lod in variants:
        if rd.any():
            rh = np.clip(0.3 * h * wide, 1.1, 3.2)[rd]
            rv = np.clip(0.33 * h, 1.2, 3.4)[rd]
            zc = h[rd] - rv
            tr = 0.1 + 0.015 * h[rd]
            if trunk_t is not None:
                instances(b, trunk_t, np.column_stack([tr, tr, zc]),
                          np.column_stack([x[rd], y[rd], 0 * zc]), trunk[rd], lod=lod)
            instances(b, crown, np.column_stack([rh, rh, rv]),
                      np.column_stack([x[rd], y[rd], zc]), leaf[rd], lod=lod, shade_bottom=0.7,
                      ctx=ctx, leaf_noise=0.12)
    if conifer.any():  # conifers are coarse already; one crown at every distance
        hc = h[conifer]
        r = np.maximum(1.0, 0.22 * hc)
        xc, yc = x[conifer], y[conifer]
        instances(b, "trunk_low", np.column_stack([0 * r + 0.14, 0 * r + 0.14, 0.3 * hc]),
                  np.column_stack([xc, yc, 0 * hc]), trunk[conifer], lod=NEAR)
        instances(b, "frustum", np.column_stack([r, r, 0.48 * hc]),
                  np.column_stack([xc, yc, 0.22 * hc]), leaf[conifer] * 0.85, shade_bottom=0.75,
                  ctx=ctx, leaf_noise=0.1)
        instances(b, "cone", np.column_stack([0.8 * r, 0.8 * r, 0.45 * hc]),
                  np.column_stack([xc, yc, 0.6 * hc]), leaf[conifer] * 0.9, shade_bottom=0.8,
                  ctx=ctx, leaf_noise=0.1)
    if bush.any():
        rh = bush_r[bush]
        instances(b, "crown_low", np.column_stack([rh, rh, 0.7 * rh]),
                  np.column_stack([x[bush], y[bush], 0.35 * rh]), leaf[bush] * 1.05,
                  lod=NEAR, shade_bottom=0.7, ctx=ctx, leaf_noise=0.12)


def _street_lamp(b: MeshBuilder, ctx: _Ctx, p: Prop, road_pts: np.ndarray) -> None:
    """A pole with an arm reaching over the nearest road and a lamp head at its end."""
    metal = np.asarray(ctx.app.metal_color)
    d2 = (road_pts[:, 0] - p.x) ** 2 + (road_pts[:, 1] - p.y) ** 2
    q = road_pts[int(np.argmin(d2))]
    to_road = np.array([q[0] - p.x, q[1] - p.y])
    to_road /= max(np.linalg.norm(to_road), 1e-6)
    yaw = math.atan2(to_road[1], to_road[0])
    h, arm = p.height, 1.8
    instances(b, "pole", [[0.09, 0.09, h]], [[p.x, p.y, 0.0]], [metal])
    boxes(b, p.x + to_road[0] * arm / 2, p.y + to_road[1] * arm / 2, yaw, arm, 0.08, h - 0.12,
          h - 0.02, metal, ao=1.0, top=False)
    hx, hy = p.x + to_road[0] * arm, p.y + to_road[1] * arm
    boxes(b, hx, hy, yaw, 0.7, 0.3, h - 0.22, h - 0.04, metal * 0.8, ao=1.0, lod=NEAR,
          top=False)
    c, s = math.cos(yaw), math.sin(yaw)
    loc = np.array([[0.3, -0.12], [0.3, 0.12], [-0.3, 0.12], [-0.3, -0.12]])
    xy = np.column_stack([hx + c * loc[:, 0] - s * loc[:, 1], hy + s * loc[:, 0] + c * loc[:, 1]])
    quads(b, np.column_stack([xy, np.full(4, h - 0.235)])[None], np.array([[0.0, 0.0, -1.0]]),
          (0.8, 0.8, 0.74), lod=NEAR, emissive=True, anchor=np.array([hx, hy]))


def _traffic_light(b: MeshBuilder, ctx: _Ctx, p: Prop, facing: np.ndarray) -> None:
    """A pole and a three-lamp head facing the cars that approach the junction."""
    h = p.height
    instances(b, "pole", [[0.1, 0.1, h - 0.2]], [[p.x, p.y, 0.0]], [ctx.app.metal_color])
    head = np.array([p.x, p.y, 0.0]) + 0.12 * facing
    boxes(b, head[0], head[1], p.yaw, 0.28, 0.4, h - 1.15, h, (0.08, 0.08, 0.08), ao=1.0,
          top=False)
    front = head + 0.16 * facing  # 2 cm proud of the head: no z-fighting far away
    for k, lamp in enumerate(((0.55, 0.07, 0.05), (0.60, 0.42, 0.05), (0.06, 0.55, 0.25))):
        at = front + np.array([0.0, 0.0, h - 0.22 - 0.35 * k])
        for sides, lod in ((10, NEAR), (4, FAR)):  # far away a lamp is a pixel or two
            disc(b, at, facing, 0.0, 0.12, lamp, sides, lod, emissive=True)


def _speed_sign(b: MeshBuilder, ctx: _Ctx, p: Prop, facing: np.ndarray) -> None:
    """A round speed-limit sign (red ring, white face, dark numerals) on a post."""
    metal = ctx.app.metal_color
    h, r = p.height, 0.38
    instances(b, "pole", [[0.045, 0.045, h - r]], [[p.x, p.y, 0.0]], [metal])
    centre = np.array([p.x, p.y, h - r]) + 0.06 * facing
    for sides, lod in ((12, NEAR), (6, FAR)):
        disc(b, centre - 0.01 * facing, -facing, 0.0, r, metal, sides, lod)
        disc(b, centre, facing, 0.0, 0.79 * r, (0.88, 0.88, 0.86), sides, lod)
        disc(b, centre, facing, 0.79 * r, r, (0.72, 0.08, 0.07), sides, lod)
    side = np.array([-facing[1], facing[0], 0.0])
    up = np.array([0.0, 0.0, 1.0])
    corners = []
    for sgn in (-1.0, 1.0):  # two numerals, as plain bars, symmetric about the sign's centre
        c = centre + 0.01 * facing + sgn * 0.09 * side
        corners.append([c + a * 0.045 * side + e * 0.11 * up
                        for a, e in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
    quads(b, np.array(corners), np.array([facing, facing]), (0.08, 0.08, 0.08), lod=NEAR)


def _fence(b: MeshBuilder, ctx: _Ctx, p: Prop) -> None:
    """Posts every ~2 m (far away every third of them) and two rails."""
    col = np.asarray(ctx.app.fence_color)
    n = max(2, round(p.length / 2.0) + 1)
    c, s = math.cos(p.yaw), math.sin(p.yaw)
    t = np.linspace(-p.length / 2, p.length / 2, n)
    keep = (np.arange(n) % 3 == 0) | (np.arange(n) == n - 1)
    boxes(b, p.x + c * t[keep], p.y + s * t[keep], p.yaw, 0.1, 0.1, 0.0, p.height, col * 0.9,
          ao=0.85)
    boxes(b, p.x + c * t[~keep], p.y + s * t[~keep], p.yaw, 0.1, 0.1, 0.0, p.height, col * 0.9,
          ao=0.85, lod=NEAR)
    for z in (0.35 * p.height, 0.8 * p.height):
        boxes(b, p.x, p.y, p.yaw, p.length, 0.05, z - 0.07, z + 0.07, col, ao=1.0)


# ---- extra scenery --------------------------------------------------------------------------


def _scenery(b: MeshBuilder, ctx: _Ctx, road_pts: np.ndarray) -> None:
    """Trees and bushes in the blocks behind the street, and a tree line around the town,
    `prop_density` times a base density, placed in mirror-canonical coordinates."""
    density = ctx.app.prop_density
    if density <= 0:
        return
    town = ctx.town
    xmin, ymin, xmax, ymax = town.bounds()
    if ctx.mx < 0:
        xmin, xmax = -xmax, -xmin
    rng = ctx.rng(7, 7)

    def jittered(x0: float, x1: float, y0: float, y1: float, spacing: float) -> np.ndarray:
        uu, vv = np.meshgrid(np.arange(x0, x1, spacing), np.arange(y0, y1, spacing))
        g = np.column_stack([uu.ravel(), vv.ravel()])
        return g + rng.uniform(-0.45, 0.45, g.shape) * spacing

    inner = jittered(xmin, xmax, ymin, ymax, 22.0 / math.sqrt(density))
    belt = jittered(xmin - 70, xmax + 70, ymin - 70, ymax + 70, 15.0 / math.sqrt(density))
    dx = np.maximum(np.maximum(xmin - belt[:, 0], belt[:, 0] - xmax), 0)
    dy = np.maximum(np.maximum(ymin - belt[:, 1], belt[:, 1] - ymax), 0)
    out = np.hypot(dx, dy)
    belt = belt[(out > 15) & (out < 70)]
    pts = np.concatenate([inner, belt])
    n = len(pts)
    heights = rng.uniform(4.0, 11.0, n)
    kind = rng.uniform(0, 1, n)
    seeds = rng.integers(0, 2**31, n)
    world = pts.copy()
    world[:, 0] *= ctx.mx
    ok = _clear_of_road(world, road_pts, ctx.w + ctx.sw + 4.5, town)
    ok &= _clear_of_props(world, town.props, 3.5)
    bush = kind > 0.8
    ok &= ~bush | (np.arange(n) < len(inner))  # bushes only in the blocks
    _trees(b, ctx, world[ok, 0], world[ok, 1], heights[ok], kind[ok] < 0.25, bush[ok],
           seeds[ok], low=True)


def _clear_of_road(xy: np.ndarray, road_pts: np.ndarray, clearance: float,
                   town: Town) -> np.ndarray:
    ok = np.ones(len(xy), dtype=bool)
    for k0 in range(0, len(xy), 512):
        blk = xy[k0:k0 + 512]
        d2 = ((blk[:, None, :] - road_pts[None, :, :]) ** 2).sum(-1).min(1)
        ok[k0:k0 + 512] = d2 > clearance ** 2
    for j in town.junctions:
        ok &= np.hypot(xy[:, 0] - j.center[0], xy[:, 1] - j.center[1]) > j.half_size + clearance
    return ok


def _clear_of_props(xy: np.ndarray, props: tuple[Prop, ...], clearance: float) -> np.ndarray:
    ok = np.ones(len(xy), dtype=bool)
    for p in props:
        reach = math.hypot(p.length, p.width) / 2 + clearance
        near = (np.abs(xy[:, 0] - p.x) < reach) & (np.abs(xy[:, 1] - p.y) < reach)
        if not near.any():
            continue
        c, s = math.cos(p.yaw), math.sin(p.yaw)
        dx, dy = xy[near, 0] - p.x, xy[near, 1] - p.y
        u = np.abs(c * dx + s * dy) - p.length / 2
        v = np.abs(-s * dx + c * dy) - p.width / 2
        d = np.hypot(np.maximum(u, 0), np.maximum(v, 0))
        ok[np.flatnonzero(near)[d < clearance]] = False
    return ok
