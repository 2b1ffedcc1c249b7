"""The actors' sun shadows: simple ones, drawn per frame over the town.

Each car and pedestrian in view casts the shadow of its box (footprint and height, as the ID
pass sees it) onto the ground it stands on: the footprint swept along the sun, a convex
polygon drawn 2 cm over the ground, multiplying what lies under it by the ratio of shade to
sun on flat ground (`shade_factor`), faded by the haze as the town's colours are. The
static town's shadows are baked into its mesh (`whydrive.sensors.shadows`); an actor's
shadow over one of them darkens it twice, and an actor just out of view casts none into it.
"""

from __future__ import annotations

import moderngl
import numpy as np

from whydrive.sensors.appearance import Appearance
from whydrive.sensors.shadows import MIN_ELEVATION_DEG
from whydrive.sensors.sky import HAZE_GLSL, HAZE_UNIFORMS, VERTEX_COLOUR_FRAGMENT

LIFT_M = 0.02
"""Over the ground and its markings (0.012 m)."""
BOX_HEIGHT_SHARE = 0.85
"""Of an actor's height, the box that casts its shadow: a car's roof is narrower than its
body, a pedestrian's head than their shoulders."""
_VERTS_PER_ACTOR = 24  # a fan of 8 triangles about the centre (some of them empty)

_VERTEX = """
#version 330
uniform mat4 u_mvp;
uniform vec3 u_shade;
""" + HAZE_UNIFORMS + """
in vec3 in_pos;
out vec3 v_col;
""" + HAZE_GLSL + """
void main() {
    gl_Position = u_mvp * vec4(in_pos, 1.0);
    v_col = hazed(u_shade, in_pos);  // u_haze is white: far away the shadow fades to 1
}
"""


def shade_factor(app: Appearance) -> np.ndarray:
    """Per channel, how much darker flat ground is in shade than in the sun (`sun_light`)."""
    sky = np.asarray(app.sky_light)
    sun = np.asarray(app.sun_color) * max(app.sun_direction[2], 0.0)
    return sky / (sky + sun)


def shadow_polygons(x: np.ndarray, y: np.ndarray, z: np.ndarray, yaw: np.ndarray,
                    length: np.ndarray, width: np.ndarray, height: np.ndarray,
                    sun: np.ndarray) -> np.ndarray:
    """Triangles (k, 8, 3, 3) of each box's shadow: its footprint swept by the shadow of its
    top, as a fan about the centre of a convex octagon (corners doubled where the sweep
    leaves them, so some triangles are empty)."""
    c, s = np.cos(yaw), np.sin(yaw)
    lx = np.array([0.5, -0.5, -0.5, 0.5])[None] * length[:, None]
    ly = np.array([0.5, 0.5, -0.5, -0.5])[None] * width[:, None]
    cx = x[:, None] + lx * c[:, None] - ly * s[:, None]  # (k, 4), counter-clockwise
    cy = y[:, None] + lx * s[:, None] + ly * c[:, None]
    corners = np.stack([cx, cy], axis=-1)
    edge = np.roll(corners, -1, axis=1) - corners
    normal = np.stack([edge[..., 1], -edge[..., 0]], axis=-1)  # outward (counter-clockwise)
    sweep = -np.asarray(sun[:2]) / sun[2] * (BOX_HEIGHT_SHARE * height)[:, None]  # (k, 2)
    ahead = (normal * sweep[:, None]).sum(-1) > 0  # edge i faces the sweep
    # The Minkowski sum of the footprint and the segment [0, sweep]: at corner i, before
    # and after it, the corner itself or swept, as the edges on either side face.
    before = corners + np.roll(ahead, 1, axis=1)[..., None] * sweep[:, None]
    after = corners + ahead[..., None] * sweep[:, None]
    ring = np.stack([before, after], axis=2).reshape(len(x), 8, 2)
    centre = ring.mean(axis=1, keepdims=True)
    ring3 = np.concatenate([ring, np.broadcast_to((z + LIFT_M)[:, None, None],
                                                  (len(x), 8, 1))], axis=-1)
    centre3 = np.concatenate([centre, (z + LIFT_M)[:, None, None]], axis=-1)
    return np.stack([np.broadcast_to(centre3, ring3.shape), ring3,
                     np.roll(ring3, -1, axis=1)], axis=2)


class ActorShadows:
    """Draws the shadows of the actors placed in a frame (`whydrive.sensors.actors.place`)."""

    def __init__(self, ctx: moderngl.Context, app: Appearance, fade_m: tuple[float, float],
                 max_actors: int = 256) -> None:
        self.ctx = ctx
        self.sun = np.asarray(app.sun_direction)
        self.enabled = app.shadows and self.sun[2] > np.sin(np.radians(MIN_ELEVATION_DEG))
        self._prog = ctx.program(vertex_shader=_VERTEX, fragment_shader=VERTEX_COLOUR_FRAGMENT)
        p = self._prog
        p["u_sun"].value = tuple(self.sun)
        p["u_haze"].value = (1.0, 1.0, 1.0)
        p["u_glow"].value = (0.0, 0.0, 0.0)
        p["u_density"].value = app.haze_density
        p["u_fade"].value = fade_m
        p["u_shade"].value = tuple(shade_factor(app))
        self._max = max_actors
        self._vbo = ctx.buffer(reserve=max_actors * _VERTS_PER_ACTOR * 12)
        self._vao = ctx.vertex_array(p, [(self._vbo, "3f", "in_pos")])

    def draw(self, mvp: np.ndarray, eye: np.ndarray, placed) -> None:
        """Multiply the frame under each placed actor's shadow (depth tested, no depth
        written: drawn after the town and the actors)."""
        if not self.enabled or not len(placed):
            return
        n = min(len(placed), self._max)
        tris = shadow_polygons(placed.x[:n], placed.y[:n], placed.z[:n], placed.yaw[:n],
                               placed.box_length[:n], placed.box_width[:n],
                               placed.height[:n], self.sun)
        self._vbo.write(tris.astype(np.float32).tobytes())
        self._prog["u_mvp"].write(mvp.T.astype(np.float32).tobytes())
        self._prog["u_eye"].value = tuple(eye)
        ctx = self.ctx
        ctx.depth_mask = False
        ctx.enable(moderngl.BLEND)
        ctx.blend_func = moderngl.DST_COLOR, moderngl.ZERO
        self._vao.render(moderngl.TRIANGLES, vertices=n * _VERTS_PER_ACTOR)
        ctx.disable(moderngl.BLEND)
        ctx.depth_mask = True

    def release(self) -> None:
        for o in (self._vao, self._vbo, self._prog):
            o.release()
