"""What moves, drawn per frame from what the env hands the camera: other cars and parked cars
(bodies with wheels, windows and lamps, in the palette colour each actor carries),
pedestrians (low-poly figures in varied clothes, legs and arms swinging with their speed),
the lit heads of the traffic lights, and the zebra crossings. Their shapes and palettes
are in `whydrive.sensors.actor_shapes`.

The camera never steps traffic: it gets `whydrive.world.traffic.actors.Actors`, the `Light`s and
the `Crossing`s of a frame and draws them as they are.

Why it is drawn this way (llvmpipe, where each draw call and each triangle costs CPU time):

* One shared mesh holds every shape (car and pedestrian, near and far versions of each, a
  lamp, a light pole, the zebras), and one multi-draw call draws all of them: one command
  per shape with an instance count, per-instance pose, scale, limb swing and three paint
  colours in a second buffer. Shapes are lit in the vertex shader (their normals turn with
  them), with the same sun, sky and haze as the baked town.
* Actors are culled by distance and against the view frustum (bounding spheres) on the CPU;
  far actors draw simpler shapes (`CAR_NEAR_M`, `PEDESTRIAN_NEAR_M`).
* Traffic-light states are drawn as discs 1 cm in front of the town mesh's dimly lit lamps:
  the lit lamp bright (larger far away, so that it stays a few pixels wide), the others
  dark. Frames without lights keep the town's own lamps untouched.
* The zebras are static per traffic: built into the shared mesh when the camera first sees
  a set of crossings, one command per crossing (culled like chunks).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import moderngl
import numpy as np

from whydrive.sensors.actor_shapes import (
    CAR_BOX_GROW_M,
    CAR_FAR_S,
    CAR_HEIGHT_M,
    CAR_PAINT,
    CAR_S,
    CAR_WIDTH_M,
    LAMP_OFF,
    LAMP_ON,
    LAMP_S,
    PED_FAR_S,
    PED_S,
    PEDESTRIAN_HEIGHT_M,
    POLE_S,
    SHAPES,
    SHIRTS,
    SKIN,
    SWING_RAD,
    TROUSERS,
    WALKER_BOX_M,
    shape_mesh,
    zebra_vertices,
)
from whydrive.sensors.appearance import Appearance
from whydrive.sensors.light_layout import LightLayout
from whydrive.sensors.sky import HAZE_GLSL
from whydrive.sensors.streets import SIDEWALK_Z, piece_xy
from whydrive.world.town import Town
from whydrive.world.traffic.actors import CAR, PARKED_CAR, Actors
from whydrive.world.traffic.lights import Light

CAR_DRAW_M = 160.0
"""Cars further than this are not drawn (a car is a few pixels there, deep in the haze)."""
PEDESTRIAN_DRAW_M = 110.0
LIGHT_DRAW_M = 120.0
CROSSING_DRAW_M = 140.0
CAR_NEAR_M = 35.0
"""Cars nearer than this draw wheels, windows and lamps; further ones a body and a cabin."""
PEDESTRIAN_NEAR_M = 25.0
INSTANCE_FLOATS = 17
"""Per instance: x, y, z, yaw; scale x, y, z, limb swing (rad); paint colours 1-3."""
_STATE_LAMP = {"r": 0, "y": 1, "G": 2}
_STRIDE_M = 1.5


# ---- where actors stand ----------------------------------------------------------------------


class StandingHeight:
    """The height of the ground a pedestrian stands on: the asphalt (on a crossing, or a
    jaywalker mid-block) or the raised sidewalk, from a raster of the town's lanes."""

    CELL_M = 0.25

    def __init__(self, town: Town) -> None:
        x0, y0, x1, y1 = town.bounds()
        self.origin = np.array([x0 - 10.0, y0 - 10.0])
        shape = (int((x1 - x0 + 20) / self.CELL_M) + 1, int((y1 - y0 + 20) / self.CELL_M) + 1)
        road = np.zeros(shape, dtype=bool)
        reach = town.lane_width / 2 + 0.05
        pts = []
        for ln in town.lanes:
            s = np.linspace(0.0, ln.length, max(2, int(ln.length / 0.4) + 1))
            pts.append(piece_xy(ln.piece, s))
        p = (np.concatenate(pts) - self.origin) / self.CELL_M
        r = int(math.ceil(reach / self.CELL_M))
        di, dj = np.meshgrid(np.arange(-r, r + 1), np.arange(-r, r + 1), indexing="ij")
        disk = (di ** 2 + dj ** 2) * self.CELL_M ** 2 <= reach ** 2
        di, dj = di[disk], dj[disk]
        ii = np.clip(np.round(p[:, 0])[:, None].astype(int) + di[None], 0, shape[0] - 1)
        jj = np.clip(np.round(p[:, 1])[:, None].astype(int) + dj[None], 0, shape[1] - 1)
        road[ii.ravel(), jj.ravel()] = True
        self.road = road

    def __call__(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        i = np.clip(((x - self.origin[0]) / self.CELL_M).round().astype(int), 0,
                    self.road.shape[0] - 1)
        j = np.clip(((y - self.origin[1]) / self.CELL_M).round().astype(int), 0,
                    self.road.shape[1] - 1)
        return np.where(self.road[i, j], 0.0, SIDEWALK_Z)


@functools.lru_cache(maxsize=4)
def standing_height(town: Town) -> StandingHeight:
    return StandingHeight(town)


# ---- per frame -------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class ActorLooks:
    """What never changes about a Traffic's actors (their kind, size and colours), as drawn:
    made once per actor layout, indexed by row every frame."""

    source: tuple[np.ndarray, ...]
    """The `Actors` arrays these are made from (id, kind, length, width, colour: the same
    objects every tick of one Traffic)."""
    car: np.ndarray
    """(n,) cars and parked cars; the others are pedestrians."""
    scale: np.ndarray
    """(n, 3) instance scale: a car's footprint and height factor, a walker's height factor."""
    height: np.ndarray
    box_length: np.ndarray
    """The 3D box's length and width: the footprint grown to hold all of the mesh (a car's
    bumpers and lamps, a walker's swinging legs and arms)."""
    box_width: np.ndarray
    radius: np.ndarray
    """Bounding-sphere radius (m) for frustum culling."""
    paint: np.ndarray
    """(n, 9) paint colours 1-3: a car's body; a walker's top, trousers and skin."""
    phase: np.ndarray
    """Each walker's own offset in the stride, so that neighbours do not march in step."""

    @classmethod
    def of(cls, actors: Actors) -> ActorLooks:
        ids, colour = actors.id, actors.colour.astype(np.int64)
        car = (actors.kind == CAR) | (actors.kind == PARKED_CAR)
        length, width = actors.length, actors.width
        size = np.where(car, width / CAR_WIDTH_M, 0.92 + 0.16 * _hash01(ids, 1))
        height = np.where(car, CAR_HEIGHT_M, PEDESTRIAN_HEIGHT_M) * size
        scale = np.where(car[:, None], np.column_stack([length, width, size]),
                         size[:, None] * np.ones(3))
        shade = (0.94 + 0.12 * _hash01(ids, 2))[:, None]
        paint = np.zeros((len(ids), 9))
        paint[car, 0:3] = np.asarray(CAR_PAINT)[colour[car] % len(CAR_PAINT)] * shade[car]
        ped = ~car
        pid = ids[ped].astype(np.int64)
        paint[ped, 0:3] = np.asarray(SHIRTS)[colour[ped] % len(SHIRTS)] * shade[ped]
        paint[ped, 3:6] = np.asarray(TROUSERS)[(pid * 7 + colour[ped]) % len(TROUSERS)]
        paint[ped, 6:9] = np.asarray(SKIN)[(pid * 3 + 1) % len(SKIN)]
        box_l = np.where(car, length + CAR_BOX_GROW_M, np.maximum(length, WALKER_BOX_M[0]))
        box_w = np.where(car, width + CAR_BOX_GROW_M, np.maximum(width, WALKER_BOX_M[1]))
        radius = 0.5 * np.sqrt(box_l ** 2 + box_w ** 2 + height ** 2)
        return cls(_looks_source(actors), car, scale, height, box_l, box_w, radius, paint,
                   _hash01(ids, 3))


def _looks_source(actors: Actors) -> tuple[np.ndarray, ...]:
    return actors.id, actors.kind, actors.length, actors.width, actors.colour


@dataclass(frozen=True, eq=False)
class Placed:
    """The actors of a frame that are in range and in view, as drawn: their rows in
    `Actors`, where they stand (x, y, z of the ground under their centre), yaw, distance
    from the eye (m), and their looks (`ActorLooks`, for all rows)."""

    rows: np.ndarray
    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    yaw: np.ndarray
    distance: np.ndarray
    looks: ActorLooks | None = None

    def __len__(self) -> int:
        return len(self.rows)

    @property
    def height(self) -> np.ndarray:
        return self.looks.height[self.rows]

    @property
    def box_length(self) -> np.ndarray:
        return self.looks.box_length[self.rows]

    @property
    def box_width(self) -> np.ndarray:
        return self.looks.box_width[self.rows]


def _hash01(ids: np.ndarray, salt: int) -> np.ndarray:
    """A fixed pseudo-random number in [0, 1) per id: per-person variety that never flickers."""
    h = (ids.astype(np.uint64) * np.uint64(2654435761) + np.uint64(salt * 97531)) % np.uint64(
        1 << 32)
    return ((h * np.uint64(2246822519)) % np.uint64(1 << 32)).astype(np.float64) / 2.0 ** 32


def spheres_in_frustum(planes: np.ndarray, centre: np.ndarray, radius: np.ndarray
                       ) -> np.ndarray:
    """Which spheres (k, 3), (k,) touch the frustum of normalised planes (6, 4)."""
    return ((centre @ planes[:, :3].T + planes[:, 3]) >= -radius[:, None]).all(1)


def frustum_planes(clip: np.ndarray) -> np.ndarray:
    """The six planes (6, 4) of a clip-from-world matrix, normals of unit length, inward."""
    planes = np.stack([clip[3] + clip[0], clip[3] - clip[0], clip[3] + clip[1],
                       clip[3] - clip[1], clip[3] + clip[2], clip[3] - clip[2]])
    return planes / np.linalg.norm(planes[:, :3], axis=1, keepdims=True)


def place_none() -> Placed:
    """No actors in view."""
    z = np.zeros(0)
    return Placed(np.zeros(0, np.int64), z, z, z, z, z)


def place(actors: Actors, looks: ActorLooks, town: Town, planes: np.ndarray,
          eye: np.ndarray) -> Placed:
    """The actors to draw this frame: active, within their kind's range, in the frustum."""
    dx, dy = actors.x - eye[0], actors.y - eye[1]
    dist2 = dx * dx + dy * dy
    keep = actors.active & (dist2 < np.where(looks.car, CAR_DRAW_M ** 2,
                                             PEDESTRIAN_DRAW_M ** 2))
    rows = np.flatnonzero(keep)
    x, y = actors.x[rows], actors.y[rows]
    z = np.zeros(len(rows))
    ped = ~looks.car[rows]
    if ped.any():
        z[ped] = standing_height(town)(x[ped], y[ped])
    centre = np.column_stack([x, y, z + looks.height[rows] / 2])
    vis = spheres_in_frustum(planes, centre, looks.radius[rows])
    r = rows[vis]
    return Placed(r, x[vis], y[vis], z[vis], actors.yaw[r],
                  np.sqrt(((centre[vis] - eye) ** 2).sum(1)), looks)


class ActorDrawer:
    """The GL side: the shared mesh, its instance buffer and the multi-draw of a frame."""

    def __init__(self, ctx: moderngl.Context, prog: moderngl.Program, app: Appearance,
                 town: Town) -> None:
        self.ctx, self.prog, self.app, self.town = ctx, prog, app, town
        self._base_v, self._base_t, self._first, self._count = shape_mesh(app)
        self._crossings: tuple = ()
        self._zebra_first = np.zeros(0, np.int64)
        self._zebra_count = np.zeros(0, np.int64)
        self._zebra_sphere = np.zeros((0, 4))
        self._vbo = self._ibo = self._vao = None
        self._inst = ctx.buffer(reserve=64 * INSTANCE_FLOATS * 4, dynamic=True)
        self._indirect = ctx.buffer(reserve=64 * 20, dynamic=True)
        self._upload(self._base_v, self._base_t)
        self._layout: LightLayout | None = None
        self._looks: ActorLooks | None = None

    def _upload(self, verts: np.ndarray, tris: np.ndarray) -> None:
        for obj in (self._vao, self._vbo, self._ibo):
            if obj is not None:
                obj.release()
        self._vbo = self.ctx.buffer(verts.astype(np.float32).tobytes())
        self._ibo = self.ctx.buffer(tris.astype(np.uint32).tobytes())
        self._bind_vao()

    def _bind_vao(self) -> None:
        if self._vao is not None:
            self._vao.release()
        self._vao = self.ctx.vertex_array(
            self.prog, [(self._vbo, "3f 3f 3f 3f", "in_pos", "in_nrm", "in_col", "in_mat"),
                        (self._inst, "4f 4f 3f 3f 3f/i", "i_pose", "i_scale", "i_paint0",
                         "i_paint1", "i_paint2")],
            index_buffer=self._ibo, index_element_size=4)

    def set_crossings(self, crossings: Sequence) -> None:
        """Build the zebras into the shared mesh (once per set of crossings)."""
        crossings = tuple(crossings)
        if crossings is self._crossings or crossings == self._crossings:
            self._crossings = crossings
            return
        zv, zt, zfirst, zsphere = zebra_vertices(crossings, self.app)
        n_base = len(self._base_t)
        self._upload(np.concatenate([self._base_v, zv]),
                     np.concatenate([self._base_t, zt + len(self._base_v)]))
        self._crossings = crossings
        self._zebra_first = zfirst + n_base
        self._zebra_count = np.diff(np.r_[zfirst, len(zt)])
        self._zebra_sphere = zsphere

    def looks(self, actors: Actors) -> ActorLooks:
        """The actors' looks, made again only when their layout changes (a new Traffic)."""
        if self._looks is None or any(a is not b for a, b in zip(
                self._looks.source, _looks_source(actors), strict=True)):
            self._looks = ActorLooks.of(actors)
        return self._looks

    def light_layout(self, lights: Sequence[Light]) -> LightLayout:
        """Where each light's lamps are (they never move: only states change)."""
        key = tuple((lt.prop, lt.position, lt.far_position) for lt in lights)
        if self._layout is None or self._layout.key != key:
            self._layout = LightLayout.of(self.town, lights, key)
        return self._layout

    def draw(self, placed: Placed, actors: Actors, lights: Sequence[Light] | None,
             planes: np.ndarray, eye: np.ndarray) -> int:
        """Draw one frame's actors, lights and zebras (the caller has set up the frame and
        the program's uniforms); returns the triangles drawn."""
        groups: list[np.ndarray] = [np.zeros((0, INSTANCE_FLOATS), np.float32)] * len(SHAPES)
        n = len(placed)
        if n:
            rows, looks = placed.rows, placed.looks
            inst = np.empty((n, INSTANCE_FLOATS), np.float64)
            inst[:, 0], inst[:, 1], inst[:, 2], inst[:, 3] = placed.x, placed.y, placed.z, \
                placed.yaw
            inst[:, 4:7] = looks.scale[rows]
            inst[:, 7] = 0.0
            inst[:, 8:17] = looks.paint[rows]
            car = looks.car[rows]
            ped = ~car
            if ped.any():
                # Legs and arms swing with the distance walked along the heading.
                yaw, s = placed.yaw[ped], looks.scale[rows[ped], 0]
                along = placed.x[ped] * np.cos(yaw) + placed.y[ped] * np.sin(yaw)
                phase = 2 * math.pi * (along / (_STRIDE_M * s) + looks.phase[rows[ped]])
                speed = actors.speed[rows[ped]]
                inst[ped, 7] = SWING_RAD * np.clip(speed / 1.4, 0.0, 1.0) * np.sin(phase)
            near = placed.distance < np.where(car, CAR_NEAR_M, PEDESTRIAN_NEAR_M)
            for shape, mask in ((CAR_S, car & near), (CAR_FAR_S, car & ~near),
                                (PED_S, ped & near), (PED_FAR_S, ped & ~near)):
                groups[shape] = inst[mask]
        if lights:
            groups[POLE_S], groups[LAMP_S] = self._light_instances(lights, planes, eye)
        cmds = []
        inst_all = []
        base = 0
        tris = 0
        for shape, g in enumerate(groups):
            if len(g):
                cmds.append((3 * self._count[shape], len(g), 3 * self._first[shape], 0, base))
                inst_all.append(g)
                base += len(g)
                tris += self._count[shape] * len(g)
        if len(self._zebra_first):
            vis = spheres_in_frustum(planes, self._zebra_sphere[:, :3], self._zebra_sphere[:, 3])
            vis &= np.hypot(self._zebra_sphere[:, 0] - eye[0],
                            self._zebra_sphere[:, 1] - eye[1]) < CROSSING_DRAW_M
            vis = np.flatnonzero(vis)
            if len(vis):
                ident = np.zeros((1, INSTANCE_FLOATS))
                ident[0, 4:7] = 1.0
                ident[0, 8:17] = 1.0
                inst_all.append(ident)
                for k in vis:
                    cmds.append((3 * self._zebra_count[k], 1, 3 * self._zebra_first[k], 0, base))
                    tris += self._zebra_count[k]
                base += 1
        if not cmds:
            return 0
        data = np.concatenate(inst_all).astype(np.float32).tobytes()
        cmd = np.array(cmds, dtype=np.uint32).tobytes()
        if len(data) > self._inst.size:
            self._inst.orphan(2 * len(data))  # the same buffer, larger: the VAO holds
        if len(cmd) > self._indirect.size:
            self._indirect.orphan(2 * len(cmd))
        self._inst.write(data)
        self._indirect.write(cmd)
        self._vao.render_indirect(self._indirect, moderngl.TRIANGLES, count=len(cmds))
        return int(tris)

    def _light_instances(self, lights: Sequence[Light], planes: np.ndarray, eye: np.ndarray
                         ) -> tuple[np.ndarray, np.ndarray]:
        """Instances of the poles the town lacks and of every lamp in range and view."""
        lay = self.light_layout(lights)
        mid = lay.centres[:, 1]
        d = np.hypot(mid[:, 0] - eye[0], mid[:, 1] - eye[1])
        keep = (d < LIGHT_DRAW_M) & spheres_in_frustum(planes, mid, np.where(lay.bare, 4.6,
                                                                              0.6))
        k = np.flatnonzero(keep)
        empty = np.zeros((0, INSTANCE_FLOATS))
        if not len(k):
            return empty, empty
        lit = np.array([_STATE_LAMP.get(lights[i].state, 0) for i in lay.light[k]])
        lamps = np.zeros((len(k), 3, INSTANCE_FLOATS))
        lamps[..., 0:3] = lay.centres[k]
        lamps[..., 3] = lay.yaw[k, None]
        on = np.arange(3)[None] == lit[:, None]
        # A lit lamp stays a few pixels across far away (up to the 35 cm between lamps).
        grow = np.clip(d[k] / 25.0, 1.0, 1.4)
        lamps[..., 4:7] = np.where(on, grow[:, None], 1.0)[..., None]
        lamps[..., 8:11] = np.where(on[..., None], np.asarray(LAMP_ON)[None],
                                    np.asarray(LAMP_OFF)[None])
        bare = k[lay.bare[k]]
        poles = np.zeros((len(bare), INSTANCE_FLOATS))
        poles[:, 0:2] = lay.position[bare]
        poles[:, 3] = lay.yaw[bare]
        poles[:, 4:7] = 1.0
        return poles, lamps.reshape(-1, INSTANCE_FLOATS)

    def release(self) -> None:
        for obj in (self._vao, self._vbo, self._ibo, self._inst, self._indirect):
            if obj is not None:
                obj.release()


VERTEX = """
#version 330
uniform mat4 u_mvp;
uniform vec3 u_eye;
uniform vec3 u_sun;
uniform vec3 u_sun_col;
uniform vec3 u_sky_light;
uniform vec3 u_ground_light;
uniform vec3 u_haze;
uniform vec3 u_glow;
uniform float u_density;
uniform vec2 u_fade;
in vec3 in_pos;
in vec3 in_nrm;
in vec3 in_col;
in vec3 in_mat;    // material (paint slot + 4 if emissive), swing sign, pivot height
in vec4 i_pose;    // x, y, z, yaw
in vec4 i_scale;   // scale x, y, z, limb swing (rad)
in vec3 i_paint0;
in vec3 i_paint1;
in vec3 i_paint2;
out vec3 v_col;
""" + HAZE_GLSL + """
void main() {
    vec3 p = in_pos;
    vec3 n = in_nrm;
    float a = i_scale.w * in_mat.y;
    if (a != 0.0) {  // a leg or an arm, about the lateral axis through its pivot
        float c = cos(a), s = sin(a);
        vec2 q = vec2(p.x, p.z - in_mat.z);
        p.xz = vec2(c * q.x - s * q.y, s * q.x + c * q.y + in_mat.z);
        n.xz = vec2(c * n.x - s * n.z, s * n.x + c * n.z);
    }
    p *= i_scale.xyz;
    n = normalize(n / i_scale.xyz);
    float cy = cos(i_pose.w), sy = sin(i_pose.w);
    vec3 w = vec3(i_pose.x + cy * p.x - sy * p.y, i_pose.y + sy * p.x + cy * p.y, i_pose.z + p.z);
    vec3 nw = vec3(cy * n.x - sy * n.y, sy * n.x + cy * n.y, n.z);
    int m = int(in_mat.x + 0.5);
    int slot = m - 4 * (m / 4);
    vec3 paint = slot == 1 ? i_paint0 : slot == 2 ? i_paint1 : slot == 3 ? i_paint2 : vec3(1.0);
    vec3 albedo = in_col * paint;
    vec3 light = max(dot(nw, u_sun), 0.0) * u_sun_col + u_ground_light
        + (u_sky_light - u_ground_light) * (0.5 + 0.5 * nw.z);
    vec3 col = m >= 4 ? albedo : albedo * light;
    gl_Position = u_mvp * vec4(w, 1.0);
    v_col = hazed(col, w);
}
"""
"""The actors' vertex shader: the instance's pose and paint, sun and sky light per vertex,
then the town's haze (`whydrive.sensors.camera`'s fragment shader writes the colour)."""


def set_lighting(prog: moderngl.Program, app: Appearance) -> None:
    """The sun, sky and ground light the town mesh was baked with."""
    prog["u_sun_col"].value = app.sun_color
    prog["u_sky_light"].value = app.sky_light
    prog["u_ground_light"].value = app.ground_light
