"""The ego car's front camera: first-person RGB frames of a town, rendered offscreen.

Rendering uses moderngl on an EGL standalone context (Mesa llvmpipe on a CPU-only
machine): no display and no X server. The town's mesh (`whydrive.sensors.scene`) is built
once per camera; each frame culls its chunks against the view frustum on the CPU, draws the
visible ones front to back with one multi-draw call, fills the empty pixels with the sky
and reads the frame back.

Speed comes from drawing few triangles and doing nothing per pixel on llvmpipe, whose cost
per frame is mostly per triangle (setup and binning) and per covered pixel: chunks out of
view are not drawn, far chunks draw simpler shapes (`LOD_M`), lighting is baked into
vertex colours and haze computed per vertex (the fragment shader only writes its input; a
texture fetch per pixel cost more than all the rest), back faces are culled, the sky dome
only covers the frame above the horizon and is drawn last, behind the town, and the far
plane (hidden by the haze, which reaches full strength there) bounds what is drawn. The
projection is flipped vertically so the frame reads back top row first, with no copy.

Traffic: the camera draws what it is handed each frame (`render(x, y, yaw, actors, lights,
crossings)`, the env's `Traffic.actors()`, `Traffic.lights()` and `Traffic.crossings`) and
never steps it. Actors go first, before the town they hide (`whydrive.sensors.actors`);
`capture` adds the ID pass (`whydrive.sensors.id_pass`): each actor's box in the frame and
the fraction of it in view, and each light head's box and lamps seen
(`whydrive.sensors.light_boxes`). Without traffic a frame is drawn exactly as before traffic
existed, bit for bit.
"""

from __future__ import annotations

import functools
import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import moderngl
import numpy as np

from whydrive.sensors import actors as actor_draw
from whydrive.sensors.actor_shadows import ActorShadows
from whydrive.sensors.appearance import Appearance
from whydrive.sensors.id_pass import ActorBoxes, IdPass, empty_boxes
from whydrive.sensors.light_boxes import LightBoxes, light_boxes, no_lights
from whydrive.sensors.scene import SceneMesh, build_scene
from whydrive.sensors.sky import HAZE_GLSL, HAZE_UNIFORMS, VERTEX_COLOUR_FRAGMENT, build_sky
from whydrive.world.route import Route
from whydrive.world.sumo_net import Crossing
from whydrive.world.town import Town
from whydrive.world.traffic import DT, Actors, Light, Traffic, TrafficConfig

NEAR_M = 0.5
"""Near plane: nothing the camera can see is closer (the road ahead is 2 m below the lens
at the frame's bottom edge); a near plane this far out keeps depth precise far away."""
FAR_M = 300.0
"""Far plane; the haze reaches full strength before it (`FADE_M`), so nothing pops."""
FADE_M = (180.0, 295.0)
LOD_M = 80.0
"""Chunks further than this (eye to box) draw their simpler shapes: rows of windows become
bands, trees coarser crowns; small details (bushes, lamp heads, sign numerals) are left out."""
FOV_DEG = 90.0
"""Default horizontal field of view of the car's camera."""
MOUNT_HEIGHT_M = 1.5
"""Default height of the camera above the road."""
LP_THREADS_DEFAULT = "2"
"""llvmpipe rasteriser threads when LP_NUM_THREADS is not set (best measured on 2 cores)."""

_VERTEX = """
#version 330
uniform mat4 u_mvp;
""" + HAZE_UNIFORMS + """
in vec3 in_pos;
in vec3 in_col;
out vec3 v_col;
""" + HAZE_GLSL + """
void main() {
    gl_Position = u_mvp * vec4(in_pos, 1.0);
    v_col = hazed(in_col, in_pos);
}
"""

_SKY_VERTEX = """
#version 330
uniform mat4 u_vp_rot;
in vec3 in_dir;
in vec3 in_col;
out vec3 v_col;
void main() {
    vec4 p = u_vp_rot * vec4(in_dir, 1.0);
    gl_Position = p.xyww;  // at the far depth: only where the town left the pixel empty
    v_col = in_col;
}
"""


@dataclass(frozen=True, eq=False)
class Capture:
    """A frame and what it shows of each actor (`ActorBoxes`, rows as in `Actors`)."""

    image: np.ndarray
    actors: ActorBoxes
    lights: LightBoxes = field(default_factory=no_lights)
    """Every light's head in the frame (rows as in the `lights` drawn; none without)."""


def _resolve_appearance(appearance: Appearance | str | None) -> Appearance:
    if appearance is None:
        return Appearance.preset("noon")
    if isinstance(appearance, str):
        return Appearance.preset(appearance)
    if isinstance(appearance, Appearance):
        return appearance
    raise TypeError(f"appearance must be an Appearance, a preset name or None, got "
                    f"{type(appearance).__name__}")


@functools.lru_cache(maxsize=8)
def _scene(town: Town, appearance: Appearance, seed: int) -> SceneMesh:
    """The town's mesh, built once per (town, look, seed): cameras made again for the same
    town (a new episode, a second camera) share it."""
    return build_scene(town, appearance, seed)


def perspective(fov_x_deg: float, aspect: float, near: float, far: float) -> np.ndarray:
    """OpenGL projection for a horizontal field of view, flipped vertically so that the
    framebuffer's first row is the top of the image."""
    fx = 1.0 / math.tan(math.radians(fov_x_deg) / 2)
    fy = fx * aspect
    return np.array([[fx, 0.0, 0.0, 0.0],
                     [0.0, -fy, 0.0, 0.0],
                     [0.0, 0.0, (far + near) / (near - far), 2 * far * near / (near - far)],
                     [0.0, 0.0, -1.0, 0.0]])


def view_rotation(yaw: float, pitch: float) -> np.ndarray:
    """World-to-eye rotation (3 x 3) of a camera looking along yaw, pitched up by `pitch`."""
    cy, sy, cp, sp = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
    # Rows: right, up (right x forward), backward; written out, as this runs every frame.
    return np.array([[sy, -cy, 0.0], [-cy * sp, -sy * sp, cp], [-cy * cp, -sy * cp, -sp]])


def boxes_in_frustum(clip: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Which axis-aligned boxes (k, 3) touch the frustum of a clip-from-world matrix:
    for each of its six planes, the box corner furthest along the plane's normal must lie
    inside (conservative: a box near a frustum corner may pass)."""
    planes = np.stack([clip[3] + clip[0], clip[3] - clip[0], clip[3] + clip[1],
                       clip[3] - clip[1], clip[3] + clip[2], clip[3] - clip[2]])
    corner = np.where(planes[:, None, :3] > 0, hi[None], lo[None])
    return ((corner * planes[:, None, :3]).sum(-1) + planes[:, None, 3] >= 0).all(0)


class Camera:
    """A forward-looking camera mounted on the car, rendering `town` as RGB frames.

    `fov_deg` is the horizontal field of view; `pitch_deg` tilts the camera up (an
    appearance with `camera_*` fields set fixes these itself). `seed` fixes
    the surface noise, the per-object colour variation, the clouds and the extra scenery;
    with the same seed, appearance and pose, frames are identical. Use as a context manager,
    or call `close()` to free the GL context. Building the scene takes about a second.
    """

    def __init__(self, town: Town | str, width: int = 640, height: int = 480,
                 fov_deg: float = FOV_DEG, mount_height_m: float = MOUNT_HEIGHT_M,
                 appearance: Appearance | str | None = None, seed: int = 0,
                 pitch_deg: float = 0.0) -> None:
        if width <= 0 or height <= 0:
            raise ValueError(f"camera size must be positive, got {width}x{height}")
        if not 1.0 <= fov_deg <= 170.0:
            raise ValueError(f"fov_deg must be within [1, 170], got {fov_deg}")
        self.town = town if isinstance(town, Town) else Town.named(town)
        self.width, self.height = int(width), int(height)
        self.appearance = _resolve_appearance(appearance)
        # A look that fixes the mount (the carla-like one) overrides the arguments.
        app = self.appearance
        self.fov_deg = float(fov_deg if app.camera_fov_deg is None else app.camera_fov_deg)
        self.mount_height_m = float(mount_height_m if app.camera_height_m is None
                                    else app.camera_height_m)
        self.pitch = math.radians(pitch_deg if app.camera_pitch_deg is None
                                  else app.camera_pitch_deg)
        self.seed = int(seed)
        self.scene: SceneMesh = _scene(self.town, self.appearance, self.seed)
        self._proj = perspective(self.fov_deg, self.width / self.height, NEAR_M, FAR_M)
        self._ctx: moderngl.Context | None = None
        self._actors: actor_draw.ActorDrawer | None = None
        self._id_pass: IdPass | None = None
        self._actor_shadows: ActorShadows | None = None
        self._open_gl()
        self.triangles_drawn = 0
        """Triangles in the chunks drawn for the last frame (after culling)."""
        self.actor_triangles_drawn = 0
        """Triangles of the actors, light heads and zebras drawn for the last frame."""
        self.actors_drawn = 0
        """Actors drawn for the last frame (in range and in view)."""

    # ---- GL set-up ----------------------------------------------------------------------

    def _open_gl(self) -> None:
        # llvmpipe reads its thread count when the first context is made.
        os.environ.setdefault("LP_NUM_THREADS", LP_THREADS_DEFAULT)
        ctx = moderngl.create_standalone_context(backend="egl")
        self._ctx = ctx
        with ctx:  # several cameras may live in one process: use this one's context
            self._build_gl(ctx)

    def _build_gl(self, ctx: moderngl.Context) -> None:
        app, sc = self.appearance, self.scene
        self._prog = ctx.program(vertex_shader=_VERTEX, fragment_shader=VERTEX_COLOUR_FRAGMENT)
        self._vbo = ctx.buffer(sc.vertices.astype(np.float32).tobytes())
        self._ibo = ctx.buffer(sc.indices.astype(np.uint32).tobytes())
        self._vao = ctx.vertex_array(self._prog, [(self._vbo, "3f 3f", "in_pos", "in_col")],
                                     index_buffer=self._ibo, index_element_size=4)
        p = self._prog
        p["u_sun"].value = app.sun_direction
        p["u_haze"].value = app.sky_horizon
        p["u_glow"].value = app.sun_glow
        p["u_density"].value = app.haze_density
        p["u_fade"].value = FADE_M
        self._u_mvp, self._u_eye = p["u_mvp"], p["u_eye"]
        self.sky = build_sky(app, self.seed)
        self._sky_prog = ctx.program(vertex_shader=_SKY_VERTEX,
                                     fragment_shader=VERTEX_COLOUR_FRAGMENT)
        self._sky_vbo = ctx.buffer(self.sky.vertices.tobytes())
        self._sky_ibo = ctx.buffer(self.sky.indices.tobytes())
        n_sky = len(self.sky.sector_first)
        self._sky_cmd = np.zeros((n_sky, 5), dtype=np.uint32)
        self._sky_cmd[:, 0] = self.sky.sector_count
        self._sky_cmd[:, 1] = 1
        self._sky_cmd[:, 2] = self.sky.sector_first
        self._sky_indirect = ctx.buffer(reserve=n_sky * 20)
        self._sky_vao = ctx.vertex_array(self._sky_prog,
                                         [(self._sky_vbo, "3f 3f", "in_dir", "in_col")],
                                         index_buffer=self._sky_ibo, index_element_size=4)
        self._u_sky = self._sky_prog["u_vp_rot"]
        self._clear = (*app.sky_horizon, 1.0)
        n_chunks = len(sc.chunk_first)
        self._indirect = ctx.buffer(reserve=max(1, n_chunks) * 20)
        # One multi-draw command per chunk: (count, instances, first index, base vertex,
        # base instance), for a chunk near the camera and for one far from it.
        self._cmd_near = np.zeros((n_chunks, 5), dtype=np.uint32)
        self._cmd_near[:, 0] = sc.chunk_near_count
        self._cmd_near[:, 1] = 1
        self._cmd_near[:, 2] = sc.chunk_first
        self._cmd_far = self._cmd_near.copy()
        self._cmd_far[:, 0] = sc.chunk_first + sc.chunk_count - sc.chunk_far_first
        self._cmd_far[:, 2] = sc.chunk_far_first
        # An RGB colour buffer reads back as RGB faster than an RGBA one converts to it.
        self._fbo = ctx.framebuffer(
            color_attachments=[ctx.renderbuffer((self.width, self.height), 3)],
            depth_attachment=ctx.depth_renderbuffer((self.width, self.height)))
        self._fbo.use()
        ctx.front_face = "cw"  # the projection flips y, which flips the winding on screen

    # ---- rendering ----------------------------------------------------------------------

    def matrices(self, x: float, y: float, yaw: float) -> tuple[np.ndarray, np.ndarray]:
        """(clip-from-world 4x4, eye position) for the car at (x, y, yaw)."""
        mvp, eye, _ = self._matrices(x, y, yaw)
        return mvp, eye

    def _matrices(self, x: float, y: float, yaw: float
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Clip-from-world, eye, and clip-from-direction (the view's rotation only)."""
        view = np.eye(4)
        view[:3, :3] = view_rotation(yaw, self.pitch)
        eye = np.array([x, y, self.mount_height_m])
        vp_rot = self._proj @ view
        view[:3, 3] = -view[:3, :3] @ eye
        return self._proj @ view, eye, vp_rot

    def visible_chunks(self, mvp: np.ndarray, eye: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Indices of the chunks whose boxes touch the view frustum, nearest first, and
        their distances (eye to box, metres)."""
        sc = self.scene
        idx = np.flatnonzero(boxes_in_frustum(mvp, sc.chunk_min, sc.chunk_max))
        gap = np.maximum(np.maximum(sc.chunk_min[idx] - eye, eye - sc.chunk_max[idx]), 0.0)
        d = np.sqrt((gap ** 2).sum(1))
        order = np.argsort(d, kind="stable")
        return idx[order], d[order]

    def render(self, x: float, y: float, yaw: float, actors: Actors | None = None,
               lights: Sequence[Light] | None = None,
               crossings: Sequence[Crossing] | None = None) -> np.ndarray:
        """The frame seen from the car at (x, y) heading `yaw` (rad): (height, width, 3)
        uint8 RGB, top row first.

        With traffic, pass what the env has this tick: `actors` (`Traffic.actors()`),
        `lights` (`Traffic.lights()`, drawn in their state) and `crossings`
        (`Traffic.crossings`, the zebras). Without them the frame is the static town's."""
        if self._ctx is None:
            raise RuntimeError("this camera is closed")
        with self._ctx:  # make this camera's context current (others may exist)
            return self._render(self._ctx, float(x), float(y), float(yaw), actors, lights,
                                crossings, False)[0]

    def capture(self, x: float, y: float, yaw: float, actors: Actors | None = None,
                lights: Sequence[Light] | None = None,
                crossings: Sequence[Crossing] | None = None) -> Capture:
        """`render`, plus every actor's box in the frame and the fraction of it in view
        (`ActorBoxes`, from the ID pass)."""
        if self._ctx is None:
            raise RuntimeError("this camera is closed")
        with self._ctx:
            image, boxes = self._render(self._ctx, float(x), float(y), float(yaw), actors,
                                        lights, crossings, True)
            heads = no_lights(len(lights or ()))
            if lights:  # the frame's depth is still in the framebuffer
                mvp, eye, _ = self._matrices(float(x), float(y), float(yaw))
                lay = self._actor_gl(self._ctx).light_layout(lights)
                heads = light_boxes(self._fbo, mvp, eye, lay.centres, lay.yaw,
                                    (self.width, self.height), NEAR_M, FAR_M, lay.light,
                                    len(lights))
        return Capture(image, boxes, heads)

    def _actor_gl(self, ctx: moderngl.Context) -> actor_draw.ActorDrawer:
        """The actors' program and buffers, made when a camera first draws traffic."""
        if self._actors is None:
            app = self.appearance
            prog = ctx.program(vertex_shader=actor_draw.VERTEX,
                               fragment_shader=VERTEX_COLOUR_FRAGMENT)
            prog["u_sun"].value = app.sun_direction
            prog["u_haze"].value = app.sky_horizon
            prog["u_glow"].value = app.sun_glow
            prog["u_density"].value = app.haze_density
            prog["u_fade"].value = FADE_M
            actor_draw.set_lighting(prog, app)
            self._actor_prog = prog
            self._actor_u_mvp, self._actor_u_eye = prog["u_mvp"], prog["u_eye"]
            self._actors = actor_draw.ActorDrawer(ctx, prog, app, self.town)
        return self._actors

    def _render(self, ctx: moderngl.Context, x: float, y: float, yaw: float,
                actors: Actors | None, lights: Sequence[Light] | None,
                crossings: Sequence[Crossing] | None, id_pass: bool
                ) -> tuple[np.ndarray, ActorBoxes | None]:
        mvp, eye, vp_rot = self._matrices(x, y, yaw)
        vis, dist = self.visible_chunks(mvp, eye)
        cmd = np.where((dist < LOD_M)[:, None], self._cmd_near[vis], self._cmd_far[vis])
        self.triangles_drawn = int(cmd[:, 0].sum()) // 3
        self._fbo.use()
        self._fbo.clear(*self._clear, depth=1.0)
        ctx.enable(moderngl.DEPTH_TEST | moderngl.CULL_FACE)
        ctx.depth_func = "<="
        placed = None
        self.actor_triangles_drawn = self.actors_drawn = 0
        if actors is not None or lights or crossings:
            # Actors first: near the camera, they hide much of the town behind them.
            drawer = self._actor_gl(ctx)
            if crossings is not None:
                drawer.set_crossings(crossings)
            planes = actor_draw.frustum_planes(mvp)
            if actors is not None and len(actors):
                placed = actor_draw.place(actors, drawer.looks(actors), self.town, planes,
                                          eye)
                self.actors_drawn = len(placed)
            else:
                placed = actor_draw.place_none()
            self._actor_u_mvp.write(mvp.T.astype(np.float32).tobytes())
            self._actor_u_eye.value = tuple(eye)
            self.actor_triangles_drawn = drawer.draw(placed, actors, lights, planes, eye)
        if len(vis):
            self._indirect.write(cmd.tobytes())
            self._u_mvp.write(mvp.T.astype(np.float32).tobytes())
            self._u_eye.value = tuple(eye)
            self._vao.render_indirect(self._indirect, moderngl.TRIANGLES, count=len(vis))
        ctx.disable(moderngl.CULL_FACE)
        if placed is not None and len(placed) and self.appearance.shadows:
            if self._actor_shadows is None:
                self._actor_shadows = ActorShadows(ctx, self.appearance, FADE_M)
            self._actor_shadows.draw(mvp, eye, placed)
        ctx.depth_mask = False  # the sky is tested against the town, but writes no depth
        sky = np.flatnonzero(boxes_in_frustum(vp_rot, self.sky.sector_min, self.sky.sector_max))
        sun_in_view = len(sky) and sky[-1] == len(self.sky.sector_first) - 1
        dome = sky[:-1] if sun_in_view else sky
        self._sky_indirect.write(self._sky_cmd[dome].tobytes())
        self._u_sky.write(vp_rot.T.astype(np.float32).tobytes())
        self._sky_vao.render_indirect(self._sky_indirect, moderngl.TRIANGLES, count=len(dome))
        if sun_in_view:  # the sun's disc and glow are added onto the dome
            ctx.enable(moderngl.BLEND)
            ctx.blend_func = moderngl.ONE, moderngl.ONE
            sun = self._sky_cmd[-1]
            self._sky_vao.render(moderngl.TRIANGLES, vertices=int(sun[0]), first=int(sun[2]))
            ctx.disable(moderngl.BLEND)
        ctx.depth_mask = True
        n = 0 if actors is None else len(actors)
        boxes_drawn = id_pass and placed is not None and len(placed) > 0
        if boxes_drawn:  # in this frame's render: llvmpipe rasterises it all at once
            if self._id_pass is None:
                self._id_pass = IdPass(ctx)
            self._id_pass.draw(self._fbo, mvp, placed, n)
        out = bytearray(self.width * self.height * 3)
        self._fbo.read_into(out, components=3, alignment=1)
        image = np.frombuffer(out, dtype=np.uint8).reshape(self.height, self.width, 3)
        if not id_pass:
            return image, None
        if not boxes_drawn:
            return image, empty_boxes(n)
        return image, self._id_pass.read(mvp, placed, n, (self.width, self.height), NEAR_M)

    def close(self) -> None:
        """Release the GL context and everything on it."""
        if self._ctx is not None:
            with self._ctx:
                for part in (self._actors, self._id_pass, self._actor_shadows):
                    if part is not None:
                        part.release()
            self._actors = self._id_pass = self._actor_shadows = None
            self._ctx.release()
            self._ctx = None

    def __enter__(self) -> Camera:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def route_pose(route: Route, at_m: float) -> tuple[float, float, float]:
    """The pose (x, y, heading) of the route sample nearest `at_m` metres from its start."""
    if not 0.0 <= at_m <= route.length:
        raise ValueError(f"at_m={at_m} is outside the route (0 to {route.length:.1f} m)")
    i = int(np.clip(np.searchsorted(route.s, at_m), 0, len(route.s) - 1))
    if i > 0 and abs(route.s[i - 1] - at_m) < abs(route.s[i] - at_m):
        i -= 1
    return float(route.x[i]), float(route.y[i]), float(route.heading[i])


WARMUP_S = 10.0
"""How long `render_route_frame` runs traffic before its frame, so that cars spread out
and lights leave their starting phases."""


def _traffic_config(traffic: TrafficConfig | str | None) -> TrafficConfig | None:
    if traffic is None:
        return None
    cfg = TrafficConfig.preset(traffic) if isinstance(traffic, str) else traffic
    return None if cfg.is_none else cfg


def route_capture(town: Town | str, seed: int, at_m: float, width: int = 640,
                  height: int = 480, appearance: Appearance | str | None = None,
                  traffic: TrafficConfig | str | None = None, warmup_s: float = WARMUP_S
                  ) -> Capture:
    """The frame (and what it shows of each actor) at `at_m` metres along
    `Route.random(town, default_rng(seed))`. With `traffic` (a preset name or a
    TrafficConfig; seed `seed`), the ego stands at that pose while traffic runs
    `warmup_s` seconds, and the frame shows it as it is then."""
    town = town if isinstance(town, Town) else Town.named(town)
    route = Route.random(town, np.random.default_rng(seed))
    x, y, yaw = route_pose(route, at_m)
    cfg = _traffic_config(traffic)
    with Camera(town, width, height, appearance=appearance, seed=seed) as cam:
        if cfg is None:
            return cam.capture(x, y, yaw)
        # No car starts where the ego stands; the ego is in SUMO all along, so cars
        # queue behind it rather than through it.
        with Traffic.create(town, cfg, seed, keep_clear=(x, y, 10.0)) as tr:
            for _ in range(max(1, round(warmup_s / DT))):
                tr.step(x, y, yaw, 0.0)
            return cam.capture(x, y, yaw, tr.actors(), tr.lights(), tr.crossings)


def render_route_frame(town: Town | str, seed: int, at_m: float, width: int = 640,
                       height: int = 480, appearance: Appearance | str | None = None,
                       traffic: TrafficConfig | str | None = None,
                       warmup_s: float = WARMUP_S) -> np.ndarray:
    """The frame at `at_m` metres along `Route.random(town, default_rng(seed))` (for
    `whydrive town view`), with `traffic` as in `route_capture`."""
    town = town if isinstance(town, Town) else Town.named(town)
    if _traffic_config(traffic) is None:
        route = Route.random(town, np.random.default_rng(seed))
        x, y, yaw = route_pose(route, at_m)
        with Camera(town, width, height, appearance=appearance, seed=seed) as cam:
            return cam.render(x, y, yaw)
    return route_capture(town, seed, at_m, width, height, appearance, traffic,
                         warmup_s).image


def nearest_ground_m(fov_deg: float = FOV_DEG, width: int = 640, height: int = 480,
                     mount_height_m: float = MOUNT_HEIGHT_M, pitch_deg: float = 0.0) -> float:
    """How far ahead of the camera (on flat ground) the bottom image row looks: the road
    nearer than this is out of view. Defaults are `Camera`'s."""
    below = math.atan(math.tan(math.radians(fov_deg) / 2) * height / width) \
        - math.radians(pitch_deg)
    return mount_height_m / math.tan(below) if below > 0 else math.inf


BENCH_SPEED_MPS = 15.0
"""The benchmark's ego speed: one pose every 0.5 m at 30 ticks a second (`DT`)."""


def benchmark_fps(town: Town | str = "town01", width: int = 640, height: int = 480,
                  frames: int = 300, runs: int = 5, appearance: Appearance | str | None = None,
                  traffic: TrafficConfig | str | None = None) -> dict:
    """Frames per second of render plus readback to numpy, full town scene, along the
    poses of random routes (one route per run, seeds 0..runs-1, a pose every 0.5 m).

    Returns {"fps": median over runs, "width", "height", "frames", "runs": fps per run,
    "cpu_ms_per_frame": median process CPU time per frame (all threads; on a shared machine
    it varies less than the wall clock), "triangles": scene size, "triangles_drawn": mean
    after culling, "lp_num_threads", "load_avg": the 1-minute load average at the start}.

    With `traffic` (a preset name or TrafficConfig) each run drives the route through that
    traffic (seed 0, warmed up `WARMUP_S`, the ego at `BENCH_SPEED_MPS`), and the figures
    are of `Camera.capture`: every actor, light head and zebra drawn, and the ID pass. The
    same poses are then rendered without traffic in the same run, interleaved run by run:
    "static" holds that baseline's fps, runs and cpu_ms_per_frame. Stepping SUMO is not
    timed (it is the env's work, not the camera's); "actors_drawn" and
    "actor_triangles_drawn" are means per frame.
    """
    town = town if isinstance(town, Town) else Town.named(town)
    cfg = _traffic_config(traffic)
    load = os.getloadavg()[0]
    routes = []
    for run in range(runs):
        route = Route.random(town, np.random.default_rng(run))
        idx = np.arange(frames) % len(route.x)
        routes.append(np.column_stack([route.x[idx], route.y[idx], route.heading[idx]]))
    per_frame: list[list[tuple]] = [[() for _ in range(frames)] for _ in range(runs)]
    if cfg is not None:
        with Traffic.create(town, cfg, 0) as tr:
            for run, poses in enumerate(routes):
                for _ in range(round(WARMUP_S / DT)):
                    tr.step(*poses[0], 0.0)
                for k, p in enumerate(poses):
                    tr.step(*p, BENCH_SPEED_MPS)
                    per_frame[run][k] = (tr.actors(), tr.lights(), tr.crossings)
    modes = ["static"] if cfg is None else ["traffic", "static"]
    fps: dict[str, list[float]] = {m: [] for m in modes}
    cpu: dict[str, list[float]] = {m: [] for m in modes}
    drawn: list[int] = []
    actors_drawn: list[int] = []
    actor_tris: list[int] = []
    with Camera(town, width, height, appearance=appearance) as cam:
        for run, poses in enumerate(routes):
            for mode in modes:
                if mode == "static":
                    def frame(k: int, p=poses) -> None:
                        cam.render(*p[k])
                else:
                    def frame(k: int, p=poses, f=per_frame[run]) -> None:
                        cam.capture(*p[k], *f[k])
                for k in range(10):  # warm up caches and shader variants
                    frame(k)
                t0, c0 = time.perf_counter(), time.process_time()
                for k in range(frames):
                    frame(k)
                    if mode == modes[0]:
                        drawn.append(cam.triangles_drawn)
                        actors_drawn.append(cam.actors_drawn)
                        actor_tris.append(cam.actor_triangles_drawn)
                fps[mode].append(frames / (time.perf_counter() - t0))
                cpu[mode].append((time.process_time() - c0) / frames * 1000)
        n_tris = cam.scene.n_triangles
    first = modes[0]
    out = {"fps": round(float(np.median(fps[first])), 1), "width": width, "height": height,
           "frames": frames, "runs": [round(f, 1) for f in fps[first]],
           "cpu_ms_per_frame": round(float(np.median(cpu[first])), 2), "triangles": n_tris,
           "triangles_drawn": int(np.mean(drawn)),
           "lp_num_threads": os.environ.get("LP_NUM_THREADS"), "load_avg": round(load, 2)}
    if cfg is not None:
        out.update({
            "traffic": traffic if isinstance(traffic, str) else "custom",
            "actors": cfg.n_actors, "actors_drawn": round(float(np.mean(actors_drawn)), 1),
            "actor_triangles_drawn": int(np.mean(actor_tris)),
            "static": {"fps": round(float(np.median(fps["static"])), 1),
                       "runs": [round(f, 1) for f in fps["static"]],
                       "cpu_ms_per_frame": round(float(np.median(cpu["static"])), 2)}})
    return out
