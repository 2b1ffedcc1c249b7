"""Mesh primitives shared by the static town and the actors: a triangle-batch builder that
lights, winds and chunks what it collects, and the low-poly shapes everything is made of
(oriented boxes, prisms and ellipsoids instanced by scale and offset, quads, discs).

Shapes are given per-vertex normals and albedo; `MeshBuilder.build` bakes the sun into the
vertex colours (the town's lighting is static) and sorts triangles into chunks the camera
culls; `MeshBuilder.unlit` hands back the same triangles unlit and unchunked, for meshes
drawn by instance whose lighting turns with them (the actors).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from whydrive.sensors.appearance import Appearance
from whydrive.sensors.noise import NoiseField

CHUNK_M = 40.0
"""Side of the square chunks culled against the view frustum."""
# Draw order inside a chunk: occluders first, the ground last.
PRIO_PROP, PRIO_MARK, PRIO_ROAD, PRIO_GRASS = range(4)
BOTH, NEAR, FAR = 0, 1, 2
"""Level of detail of a triangle: NEAR ones are drawn only in chunks closer than the
camera's LOD distance, FAR ones only beyond it (a simpler stand-in for a NEAR shape, in the
same chunk: both are placed by the object's anchor), BOTH always."""
_LOD_RANK = {NEAR: 0, BOTH: 1, FAR: 2}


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


def sun_light(app: Appearance, normals: np.ndarray, direct: bool = True) -> np.ndarray:
    """Light (n, 3) falling on surfaces with these unit normals: direct sun (Lambert) plus
    a sky/ground hemisphere ambient; without `direct`, in shadow, the ambient alone."""
    up = (0.5 + 0.5 * normals[:, 2])[:, None]
    ground, sky = np.asarray(app.ground_light), np.asarray(app.sky_light)
    ambient = ground + (sky - ground) * up
    if not direct:
        return ambient
    diffuse = np.maximum(normals @ np.asarray(app.sun_direction), 0.0)[:, None]
    return diffuse * np.asarray(app.sun_color) + ambient


def _with_shadows(app: Appearance, p: np.ndarray, nrm: np.ndarray, albedo: np.ndarray,
                  emit: np.ndarray, tris: np.ndarray, key: np.ndarray) -> tuple[np.ndarray, ...]:
    """The wound mesh with the props' shadows on the ground added as shaded copies
    (`whydrive.sensors.shadows`); also returns which vertices are in shadow."""
    from whydrive.sensors.shadows import shadow_copies

    a, b, c = p[tris[:, 0]], p[tris[:, 1]], p[tris[:, 2]]
    face = np.cross(b - a, c - a)
    face_z = face[:, 2] / np.linalg.norm(face, axis=1)
    prio, rank = key % 8, key // 8
    lit = ~emit[tris].any(axis=1)
    ground = (prio != PRIO_PROP) & (face_z > 0.99) & lit
    occluder = (prio == PRIO_PROP) & (rank >= _LOD_RANK[BOTH]) & lit
    pos, src, w = shadow_copies(p, tris, ground, occluder, np.asarray(app.sun_direction))
    n_new = len(pos)
    shaded = np.zeros(len(p) + n_new, dtype=bool)
    if not n_new:
        return p, nrm, albedo, emit, tris, key, shaded
    shaded[len(p):] = True
    new_albedo = (w[:, :, None] * albedo[tris[src]]).sum(axis=1)
    new_tris = len(p) + np.arange(n_new).reshape(-1, 3)
    # Wound upwards like the ground under them; drawn before it (PRIO_PROP), which the
    # depth test then rejects where the copy covers it.
    q = pos[new_tris - len(p)]
    up = np.cross(q[:, 1] - q[:, 0], q[:, 2] - q[:, 0])[:, 2] < 0
    new_tris[up] = new_tris[up][:, [0, 2, 1]]
    new_key = (key[src[::3]] // 8 * 8 + PRIO_PROP).astype(key.dtype)
    return (np.concatenate([p, pos]), np.concatenate([nrm, np.tile([0.0, 0.0, 1.0], (n_new, 1))]),
            np.concatenate([albedo, new_albedo]), np.concatenate([emit, np.zeros(n_new, bool)]),
            np.concatenate([tris, new_tris]), np.concatenate([key, new_key]), shaded)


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

    def _wound(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                              np.ndarray]:
        """Positions, unit normals, albedo, emissive flags, and the non-degenerate triangles
        wound to face their normals, with their sort keys."""
        p = np.concatenate(self._pos)
        nrm = np.concatenate(self._nrm)
        nrm = nrm / np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
        albedo = np.concatenate(self._col)
        emit = np.concatenate(self._emit)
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
        return p, nrm, albedo, emit, tris, key

    @property
    def empty(self) -> bool:
        return not self._pos

    def unlit(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(positions, unit normals, albedo, emissive flags, triangles (m, 3)) in the order
        added, windings fixed: for a mesh lit where it is drawn."""
        p, nrm, albedo, emit, tris, _ = self._wound()
        return p, nrm, albedo, emit, tris

    def build(self, app: Appearance, chunk_m: float = CHUNK_M) -> SceneMesh:
        p, nrm, albedo, emit, tris, key = self._wound()
        shaded = np.zeros(len(p), dtype=bool)
        if app.shadows:
            p, nrm, albedo, emit, tris, key, shaded = _with_shadows(
                app, p, nrm, albedo, emit, tris, key)
        light = sun_light(app, nrm)
        # In shadow: the sky's light alone (sun_light without its Lambert term).
        light[shaded] = sun_light(app, nrm[shaded], direct=False)
        col = np.where(emit[:, None], albedo, albedo * light)
        centroid = p[tris].mean(axis=1)[:, :2]
        anchor = np.concatenate(self._anchor)
        anchor = np.concatenate([anchor, np.full((len(p) - len(anchor), 2), np.nan)])[tris[:, 0]]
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


def grid_tris(rows: int, cols: int) -> np.ndarray:
    """Two triangles per cell of a rows x cols vertex grid (row-major)."""
    idx = np.arange(rows * cols).reshape(rows, cols)
    a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
    c, d = idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    return np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])



class TextureNoise(Protocol):
    """Where instanced shapes take their leaf noise from (the town mesh's build context)."""

    k: float
    n_fine: NoiseField

    def noise(self, field: NoiseField, xy: np.ndarray) -> np.ndarray: ...


# ---- shape templates ------------------------------------------------------------------------


def _ellipsoid_template(sides: int, rings: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A unit sphere as a latitude-longitude mesh: vertices, normals, triangles."""
    th = np.linspace(0, math.pi, rings + 1)
    ph = np.linspace(0, 2 * math.pi, sides + 1)
    tt, pp = np.meshgrid(th, ph, indexing="ij")
    unit = np.stack([np.sin(tt) * np.cos(pp), np.sin(tt) * np.sin(pp), np.cos(tt)], -1)
    unit = unit.reshape(-1, 3)
    return unit, unit.copy(), grid_tris(rings + 1, sides + 1)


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
    tris = grid_tris(2, n)
    if cap and top_ratio > 0:
        top = np.column_stack([top_ratio * ca[:-1], top_ratio * sa[:-1], np.ones(sides)])
        fan = np.stack([np.zeros(sides - 2, int), np.arange(1, sides - 1),
                        np.arange(2, sides)], 1) + len(pos)
        pos = np.vstack([pos, top])
        nrm = np.vstack([nrm, np.tile([0.0, 0.0, 1.0], (sides, 1))])
        tris = np.vstack([tris, fan])
    return pos, nrm, tris


TEMPLATES = {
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
              shade_bottom: float = 1.0, ctx: TextureNoise | None = None,
              leaf_noise: float = 0.0) -> None:
    """Many copies of a template, each scaled (N, 3) and moved (N, 3), in one batch, each
    anchored at its offset. Normals follow the scaling (inverse transpose); `shade_bottom`
    darkens the underside (leaves shadow each other); `leaf_noise` varies the colour."""
    tp, tn, tt = TEMPLATES[template]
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

