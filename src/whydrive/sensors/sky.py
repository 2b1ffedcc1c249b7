"""The sky: a dome of directions around the camera, coloured per vertex on the CPU.

The sky is the same for every camera position, so its colours (zenith to horizon gradient,
glow towards the sun, clouds) are computed once per `Appearance`; drawing it then costs no
per-pixel maths. The sun's disc and its tight glow, too sharp for the dome's vertices, are
a small overlay added onto the dome, fading to nothing at its rim. The sky is drawn after
the town at the far depth, behind it, and only its sectors in view; the frame is cleared
to the horizon colour first, which is what a camera pitched down sees under the dome's
lower edge. At the horizon the sky has exactly the haze colour that distant geometry fades
into (`haze_color`), so the town meets the sky seamlessly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from whydrive.sensors.appearance import Appearance
from whydrive.sensors.noise import NoiseField

HAZE_SUN_POWER = 8.0
"""Sharpness of the haze's glow towards the sun; the camera's vertex shader uses the same."""
HAZE_UNIFORMS = """
uniform vec3 u_eye;
uniform vec3 u_sun;
uniform vec3 u_haze;
uniform vec3 u_glow;
uniform float u_density;
uniform vec2 u_fade;
"""
"""The uniforms `HAZE_GLSL` reads, for a vertex shader to declare before it."""
VERTEX_COLOUR_FRAGMENT = """
#version 330
in vec3 v_col;
out vec4 f_color;
void main() {
    f_color = vec4(v_col, 1.0);
}
"""
"""The fragment shader of everything lit per vertex: it writes its input colour."""

HAZE_GLSL = """
vec3 hazed(vec3 col, vec3 w) {
    vec3 d = w - u_eye;
    float dist = length(d);
    float fog = max(1.0 - exp(-u_density * dist), smoothstep(u_fade.x, u_fade.y, dist));
    vec3 haze = u_haze + u_glow * pow(max(dot(d / max(dist, 1e-3), u_sun), 0.0), POWER);
    return mix(col, haze, fog);
}
""".replace("POWER", f"{HAZE_SUN_POWER:.1f}")
"""The vertex shaders' haze (the town's and the actors'): `col` seen from `u_eye` at world
point `w` through the appearance's haze, fading to it by `u_fade`. Needs the uniforms u_eye,
u_sun, u_haze, u_glow, u_density and u_fade declared before it."""

_ELEVATIONS_DEG = (-2.5, 0, 1.5, 3, 5, 8, 12, 17, 23, 30, 38, 47, 57, 68, 79, 90)
# The dome stops just below the horizon: lower down the ground always covers the frame
# (it reaches past the far plane), and the frame is cleared to the horizon colour, so
# rasterising the lower dome would cost a full layer of pixels for nothing.
_AZIMUTHS = 96
_SECTORS = 16
_SUN_RADIUS_DEG = 1.0
_HALO_RINGS_DEG = (1.0, 2.0, 3.5, 5.5, 8.0, 11.0, 15.0, 20.0, 26.0)
_HALO_POWER = 64.0  # the tight glow around the sun


def haze_color(app: Appearance, dirs: np.ndarray) -> np.ndarray:
    """The haze (fog) colour seen along unit directions (n, 3)."""
    sun = np.array(app.sun_direction)
    glow = np.maximum(dirs @ sun, 0.0) ** HAZE_SUN_POWER
    return np.asarray(app.sky_horizon) + glow[:, None] * np.asarray(app.sun_glow)


def cloud_alpha(app: Appearance, dirs: np.ndarray, seed: int) -> np.ndarray:
    """Cloud opacity along directions: noise on a flat cloud ceiling 1 km up, thresholded
    by `cloud_cover`, fading out towards the horizon (where the ceiling is far and flat)."""
    if app.cloud_cover <= 0:
        return np.zeros(len(dirs))
    big = NoiseField(seed + 11, 700.0, 12000.0)
    small = NoiseField(seed + 12, 220.0, 6000.0)
    mx = -1.0 if app.mirror_x else 1.0
    reach = 1000.0 / (np.maximum(dirs[:, 2], 0.0) + 0.08)
    x, y = mx * dirs[:, 0] * reach, dirs[:, 1] * reach
    val = 0.75 * big(x, y) + 0.35 * small(x, y)
    threshold = 1.6 - 3.2 * app.cloud_cover  # cover 0 -> no cloud, 1 -> (almost) all cloud
    alpha = np.clip((val - threshold) / 1.2, 0.0, 1.0)
    horizon = np.clip((dirs[:, 2] - 0.02) / 0.25, 0.0, 1.0)
    return alpha * horizon * 0.9


def sky_color(app: Appearance, dirs: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Sky colours along directions, and the cloud opacity there."""
    sun = np.array(app.sun_direction)
    haze = haze_color(app, dirs)
    e = np.clip(dirs[:, 2], 0.0, 1.0)
    t = e ** 0.5
    col = haze * (1 - t[:, None]) + np.asarray(app.sky_zenith) * t[:, None]
    cos_sun = np.maximum(dirs @ sun, 0.0)
    alpha = cloud_alpha(app, dirs, seed)
    lit = np.asarray(app.cloud_color) * (0.72 + 0.3 * cos_sun ** 4)[:, None]
    col = col * (1 - alpha[:, None]) + lit * alpha[:, None]
    return col, alpha


def _dir(az: np.ndarray, el: np.ndarray) -> np.ndarray:
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1)


@dataclass(frozen=True)
class SkyMesh:
    """The dome as triangles grouped in azimuth sectors, so the camera can cull the sectors
    out of view like the town's chunks; the last group is the sun, drawn additively."""

    vertices: np.ndarray
    """(n, 6) float32: unit direction, colour."""
    indices: np.ndarray
    """(3 m,) uint32, sorted by sector."""
    sector_first: np.ndarray
    sector_count: np.ndarray
    sector_min: np.ndarray
    """(k, 3) box of each sector's directions."""
    sector_max: np.ndarray


def build_sky(app: Appearance, seed: int = 0) -> SkyMesh:
    """The sky mesh for an appearance. The azimuth grid is symmetric about the y axis, so
    the mirrored appearance gives the mirrored dome."""
    el = np.radians(np.array(_ELEVATIONS_DEG, dtype=float))
    az = math.pi / 2 + np.linspace(-math.pi, math.pi, _AZIMUTHS + 1)
    ee, aa = np.meshgrid(el, az, indexing="ij")
    dirs = _dir(aa.ravel(), ee.ravel())
    col, _ = sky_color(app, dirs, seed)
    na = _AZIMUTHS + 1
    idx = np.arange(len(el) * na).reshape(len(el), na)
    a, b = idx[:-1, :-1], idx[:-1, 1:]
    c, d = idx[1:, 1:], idx[1:, :-1]
    column = np.broadcast_to(np.arange(_AZIMUTHS)[None, :], a.shape)
    groups = [[] for _ in range(_SECTORS + 1)]
    sector = (column * _SECTORS // _AZIMUTHS).ravel()
    dome = np.concatenate([np.stack([a.ravel(), b.ravel(), c.ravel()], 1),
                           np.stack([a.ravel(), c.ravel(), d.ravel()], 1)])
    dome_sector = np.concatenate([sector, sector])
    for k in range(_SECTORS):
        groups[k].append(dome[dome_sector == k])
    verts = [np.column_stack([dirs, col])]
    n0 = len(dirs)
    # The sun's disc and its tight glow: an overlay added onto the dome (it is too sharp for
    # the dome's vertices), fading to nothing at its rim, so it has no visible edge.
    sun = np.array(app.sun_direction)
    side = np.cross(sun, [0.0, 0.0, 1.0])
    side = side / max(np.linalg.norm(side), 1e-9)
    up = np.cross(side, sun)
    k = 24
    ang = np.linspace(0, 2 * math.pi, k + 1)[:-1]
    radii = (0.0, *_HALO_RINGS_DEG)
    rings = []
    for r_deg in radii:
        r = math.tan(math.radians(r_deg))
        p = sun + r * (np.cos(ang)[:, None] * side + np.sin(ang)[:, None] * up)
        rings.append(p / np.linalg.norm(p, axis=1, keepdims=True))
    sdirs = np.concatenate(rings)
    base, alpha = sky_color(app, sdirs, seed)
    clear = (1 - alpha)[:, None] * min(1.0, max(0.0, (app.sun_elevation_deg + 1.0) / 3.0))
    cos_sun = np.clip(sdirs @ sun, 0.0, 1.0)
    rim = math.cos(math.radians(_HALO_RINGS_DEG[-1])) ** _HALO_POWER
    glow = np.maximum(cos_sun ** _HALO_POWER - rim, 0.0) / (1 - rim)
    add = np.asarray(app.sun_glow)[None, :] * 0.8 * glow[:, None]
    in_disc = np.repeat([r <= _SUN_RADIUS_DEG for r in radii], k)[:, None]
    add = np.where(in_disc, np.maximum(np.asarray(app.sun_disc) - base, add), add) * clear
    verts.append(np.column_stack([sdirs, add]))
    ring = np.arange(k)
    for r in range(len(radii) - 1):
        i0, i1 = n0 + r * k + ring, n0 + (r + 1) * k + ring
        j0, j1 = n0 + r * k + (ring + 1) % k, n0 + (r + 1) * k + (ring + 1) % k
        groups[_SECTORS].append(np.stack([i0, j0, j1], 1))
        groups[_SECTORS].append(np.stack([i0, j1, i1], 1))
    vtx = np.concatenate(verts)
    tris = [np.concatenate(g) for g in groups]
    counts = np.array([3 * len(t) for t in tris])
    first = np.r_[0, np.cumsum(counts)[:-1]]
    lo = np.array([vtx[t.ravel(), :3].min(0) for t in tris])
    hi = np.array([vtx[t.ravel(), :3].max(0) for t in tris])
    return SkyMesh(vtx.astype(np.float32), np.concatenate(tris).ravel().astype(np.uint32),
                   first, counts, lo, hi)
