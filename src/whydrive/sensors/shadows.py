"""Sun shadows of the static town, baked into its mesh as shaded copies of the ground.

CARLA's frames have long shadows of buildings and trees across the road; a model that never
saw a shadow reads a dark band as something on the road (issue 18). The town's lighting is
baked into vertex colours (`whydrive.sensors.mesh`), and so are its shadows: every prop
triangle is projected along the sun onto the ground plane, and wherever that shadow falls
on a flat ground triangle (asphalt, marking, sidewalk, grass) a copy of the covered part is
laid just above it, with the same albedo (interpolated over the ground triangle, so the
texture noise carries on) and lit by the sky alone. The copies are ordinary triangles of
the town mesh, culled and drawn with it: a shadow costs its triangles, nothing per pixel
(a deferred shadow-map pass cost 5.5 ms a frame on llvmpipe, more than the whole frame).

Walls are not shadowed (a wall facing away from the sun is already dark; one facing it
behind another building keeps its light), and the shadow is cast onto the plane z = 0
whatever the ground's height (the 0.15 m of a sidewalk moves a shadow by a few centimetres).
The actors' shadows are drawn per frame by `whydrive.sensors.actors`.
"""

from __future__ import annotations

import numpy as np
import shapely

DECAL_LIFT_M = 0.006
"""How far a shadow copy floats over its ground triangle: under the markings (which float
0.012 m over the asphalt, and get their own copies), far enough for the depth buffer."""
MIN_ELEVATION_DEG = 3.0
"""Below this the sun lights nothing directly and nothing casts a shadow."""
_OCCLUDER_MIN_Z = 0.25
_GRID_M = 0.01
"""Triangles wholly below this (curbs, sidewalks) cast no shadow worth drawing."""


def shadow_copies(p: np.ndarray, tris: np.ndarray, ground: np.ndarray,
                  occluder: np.ndarray, sun: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The shaded copies of the ground under the occluders' shadows.

    :param p: (n, 3) vertex positions.
    :param tris: (m, 3) triangles.
    :param ground: (m,) bool: flat, upward-facing ground triangles that receive shadows.
    :param occluder: (m,) bool: triangles that cast them.
    :param sun: unit vector towards the sun.
    :returns: (positions (k, 3), source (k,) index of the ground triangle each new vertex lies
        on, weights (k, 3) its barycentric coordinates there, to interpolate the ground's
        albedo); every three consecutive vertices are one triangle.
    """
    empty = (np.zeros((0, 3)), np.zeros(0, dtype=np.int64), np.zeros((0, 3)))
    sun = np.asarray(sun, dtype=np.float64)
    if sun[2] <= np.sin(np.radians(MIN_ELEVATION_DEG)) or not ground.any():
        return empty
    occ = tris[occluder]
    occ = occ[p[occ][:, :, 2].max(axis=1) > _OCCLUDER_MIN_Z]
    # The shadow of a closed shape is the union of its sunlit faces' shadows: the faces
    # turned away from the sun (wound outwards, `MeshBuilder`) add nothing but work.
    q = p[occ]
    faces = np.cross(q[:, 1] - q[:, 0], q[:, 2] - q[:, 0])
    occ = occ[faces @ sun > 1e-9]
    if not len(occ):
        return empty
    # Each occluder vertex's shadow on z = 0, along the sun; a vertex under the ground
    # (the foot of a wall) stays where it is.
    pts = p[occ]
    up = np.maximum(pts[:, :, 2], 0.0) / sun[2]
    shadow_xy = pts[:, :, :2] - up[:, :, None] * sun[None, None, :2]
    ring = np.concatenate([shadow_xy, shadow_xy[:, :1]], axis=1)
    polys = shapely.polygons(ring)
    polys = polys[shapely.area(polys) > 1e-4]
    if not len(polys):
        return empty
    # One union (on a 1 cm grid: GEOS's overlay of many slivers is not robust in floats),
    # cut into its disjoint parts, each cut again by every ground triangle it touches.
    parts = shapely.get_parts(shapely.union_all(polys, grid_size=_GRID_M))
    g_idx = np.flatnonzero(ground)
    g_pts = p[tris[g_idx]]
    g_polys = shapely.polygons(np.concatenate([g_pts[:, :, :2], g_pts[:, :1, :2]], axis=1))
    gi, pi = shapely.STRtree(parts).query(g_polys, predicate="intersects")
    if not len(gi):
        return empty
    cover = shapely.intersection(parts[pi], g_polys[gi], grid_size=_GRID_M)
    keep = shapely.area(cover) > 1e-4
    cover, gi = cover[keep], gi[keep]
    pieces = shapely.constrained_delaunay_triangles(shapely.make_valid(cover))
    n_per = shapely.get_num_geometries(pieces)
    tri_geoms = shapely.get_parts(pieces)
    if not len(tri_geoms):
        return empty
    coords = shapely.get_coordinates(tri_geoms).reshape(len(tri_geoms), 4, 2)[:, :3]
    out_xy = [coords.reshape(-1, 2)]
    out_src = [np.repeat(g_idx[gi], 3 * n_per)]
    xy = np.concatenate(out_xy)
    src = np.concatenate(out_src)
    # Barycentric weights of each new vertex in its ground triangle.
    tri_pts = p[tris[src]]
    a, b, c = tri_pts[:, 0, :2], tri_pts[:, 1, :2], tri_pts[:, 2, :2]
    v0, v1, v2 = b - a, c - a, xy - a
    den = v0[:, 0] * v1[:, 1] - v1[:, 0] * v0[:, 1]
    wb = (v2[:, 0] * v1[:, 1] - v1[:, 0] * v2[:, 1]) / den
    wc = (v0[:, 0] * v2[:, 1] - v2[:, 0] * v0[:, 1]) / den
    w = np.clip(np.stack([1.0 - wb - wc, wb, wc], axis=1), 0.0, 1.0)
    w /= w.sum(axis=1, keepdims=True)
    z = (w * tri_pts[:, :, 2]).sum(axis=1) + DECAL_LIFT_M
    return np.column_stack([xy, z]), src, w
