"""What the camera actually sees of each actor: its box in the frame and how much of it is
visible, from an ID pass over the actors' 3D bounding boxes.

After the frame is drawn (town, actors, sky), each actor placed in it is drawn again as its
3D bounding box (grown to hold all of its mesh) into the same framebuffer, colours blended
away and no depth written, twice:

1. tested against the frame's depth: a fragment of a box's front faces that no town and no
   other actor's mesh hides adds one to its actor's visible count in a storage buffer
   (the actor's own mesh lies inside its box, behind those faces; boxes never hide each
   other, so an actor seen between a walker's legs counts there);
2. without any depth test: every fragment of a box's front faces adds one to its actor's
   full count. Front faces tile a box's silhouette exactly once, so that is the pixels the
   box would cover with nothing in front of it, clipped to the frame like the visible ones.

Both count every other pixel each way (`COUNT_STEP`): atomic adds cost about as much as
the rest of the pass.

Their ratio is the visible fraction of the box, on the same pixels with the same
rasterisation, and 1 for an actor in plain view. It all runs in the frame's own render (one
llvmpipe scene, so no second flush and wait) and reads back one small buffer; there is no ID
image to read and count. The 2D box comes from projecting the 3D box's corners (edges cut at
the near plane), at full resolution.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import moderngl
import numpy as np

from whydrive.sensors.actors import Placed
from whydrive.sensors.mesh import MeshBuilder, boxes

_VERTEX = """
#version 430
uniform mat4 u_mvp;
in vec3 in_pos;
in vec4 i_pose;   // x, y, z of the box's floor centre, yaw
in vec4 i_size;   // length, width, height, actor row + 1
flat out int v_id;
void main() {
    vec3 p = in_pos * i_size.xyz;
    float c = cos(i_pose.w), s = sin(i_pose.w);
    gl_Position = u_mvp * vec4(i_pose.x + c * p.x - s * p.y, i_pose.y + s * p.x + c * p.y,
                               i_pose.z + p.z, 1.0);
    v_id = int(i_size.w + 0.5);
}
"""

_FRAGMENT = """
#version 430
// The depth test runs before the counting: only fragments that pass it are counted.
layout(early_fragment_tests) in;
layout(std430, binding = 0) buffer Counts { uint counts[]; };  // per row + 1: visible, full
uniform int u_mode;  // 1: count visible pixels, 2: count every pixel
flat in int v_id;
out vec4 f_color;
void main() {
    ivec2 px = ivec2(gl_FragCoord.xy);
    // Every other pixel each way: the atomic adds are most of this pass's cost.
    if (((px.x | px.y) & 1) == 0) atomicAdd(counts[2 * v_id + u_mode - 1], 1u);
    f_color = vec4(0.0);  // blended away: the frame's colours stay as they are
}
"""

COUNT_STEP = 2
"""Pixels are counted on every COUNT_STEP-th column and row (the shader's `& 1`): a 320x240
grid for a 640x480 frame, finer than it needs to be to tell hidden from seen."""

# The 12 edges of a box by corner index (corner k: bit 0 x, bit 1 y, bit 2 z).
_EDGES = np.array([(0, 1), (2, 3), (4, 5), (6, 7), (0, 2), (1, 3), (4, 6), (5, 7),
                   (0, 4), (1, 5), (2, 6), (3, 7)])
_CORNERS = np.array([[(k & 1) - 0.5, ((k >> 1) & 1) - 0.5, (k >> 2) & 1] for k in range(8)],
                    dtype=np.float64)


@dataclass(frozen=True, eq=False)
class ActorBoxes:
    """Every actor of a frame (rows as in `Actors`) as the camera sees it.

    `box`: (n, 4) x0, y0, x1, y1 in frame pixels (x right, y down, top-left origin) of its
    projected 3D bounding box, clipped to the frame; NaN where it is not in the frame.
    `box_px`: frame pixels its box's silhouette covers (what the actor would cover with
    nothing in front of it); `visible_px`: those it does cover, nothing nearer in front
    (both counted on every other pixel each way, `COUNT_STEP`, times 4); `visible`: their
    ratio (0 where not in view, or too small to cover a counted pixel). `distance_m`: eye
    to the box's centre (inf where the actor is not drawn: inactive, out of range or out of
    view).
    """

    box: np.ndarray
    box_px: np.ndarray
    visible_px: np.ndarray
    visible: np.ndarray
    distance_m: np.ndarray

    def __len__(self) -> int:
        return len(self.box)

    @property
    def in_view(self) -> np.ndarray:
        """Actors whose box is in the frame (visible or hidden)."""
        return ~np.isnan(self.box[:, 0])


def empty_boxes(n: int) -> ActorBoxes:
    """The boxes of a frame with no actor in view."""
    return ActorBoxes(np.full((n, 4), np.nan, np.float32), np.zeros(n, np.int32),
                      np.zeros(n, np.int32), np.zeros(n, np.float32),
                      np.full(n, np.inf, np.float32))


class Boxes3D(Protocol):
    """Upright 3D boxes as `project_boxes` reads them: the floor centre, yaw and size of each
    (`Placed` actors, or a frame's light heads in `light_boxes`)."""

    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    yaw: np.ndarray

    @property
    def box_length(self) -> np.ndarray: ...

    @property
    def box_width(self) -> np.ndarray: ...

    @property
    def height(self) -> np.ndarray: ...

    def __len__(self) -> int: ...


def project_boxes(clip: np.ndarray, placed: Boxes3D, width: int, height: int,
                  near: float) -> np.ndarray:
    """2D boxes (k, 4) in frame pixels of the placed actors' 3D boxes, clipped to the frame,
    NaN where none of a box is in front of the near plane or inside the frame."""
    k = len(placed)
    c, s = np.cos(placed.yaw), np.sin(placed.yaw)
    dims = np.stack([placed.box_length, placed.box_width, placed.height], 1)
    local = _CORNERS[None] * dims[:, None]
    wx = placed.x[:, None] + c[:, None] * local[..., 0] - s[:, None] * local[..., 1]
    wy = placed.y[:, None] + s[:, None] * local[..., 0] + c[:, None] * local[..., 1]
    wz = placed.z[:, None] + local[..., 2]
    pts = np.stack([wx, wy, wz, np.ones_like(wx)], -1) @ clip.T  # (k, 8, 4)
    w = pts[..., 3]
    front = w > near
    if front.all():  # the usual case: no box reaches behind the near plane
        u = (pts[..., 0] / w + 1) * width / 2
        v = (pts[..., 1] / w + 1) * height / 2
        out = np.column_stack([u.min(1), v.min(1), u.max(1), v.max(1)])
        return _clipped(out, width, height)
    a, b = pts[:, _EDGES[:, 0]], pts[:, _EDGES[:, 1]]
    wa, wb = w[:, _EDGES[:, 0]], w[:, _EDGES[:, 1]]
    cross = (wa > near) != (wb > near)
    t = np.where(cross, (wa - near) / np.where(cross, wa - wb, 1.0), 0.0)
    cut = a + t[..., None] * (b - a)
    cand = np.concatenate([pts, cut], 1)
    ok = np.concatenate([front, cross], 1)
    cw = np.where(ok, cand[..., 3], 1.0)
    u = np.where(ok, (cand[..., 0] / cw + 1) * width / 2, np.nan)
    v = np.where(ok, (cand[..., 1] / cw + 1) * height / 2, np.nan)
    out = np.full((k, 4), np.nan)
    has = ok.any(1)
    if has.any():
        with np.errstate(invalid="ignore"):
            out[has] = np.column_stack([np.nanmin(u[has], 1), np.nanmin(v[has], 1),
                                        np.nanmax(u[has], 1), np.nanmax(v[has], 1)])
    return _clipped(out, width, height)


def _clipped(out: np.ndarray, width: int, height: int) -> np.ndarray:
    """Boxes (k, 4) clipped to the frame, NaN where nothing of them is left."""
    out[:, [0, 2]] = np.clip(out[:, [0, 2]], 0, width)
    out[:, [1, 3]] = np.clip(out[:, [1, 3]], 0, height)
    with np.errstate(invalid="ignore"):
        off = ~((out[:, 2] > out[:, 0]) & (out[:, 3] > out[:, 1]))
    out[off] = np.nan
    return out


class IdPass:
    """The GL side of the ID pass, on the camera's context. `draw` runs inside the frame's
    render, after everything else; `read` after the frame's colours are read back."""

    def __init__(self, ctx: moderngl.Context) -> None:
        self.ctx = ctx
        self._prog = ctx.program(vertex_shader=_VERTEX, fragment_shader=_FRAGMENT)
        self._u_mvp, self._u_mode = self._prog["u_mvp"], self._prog["u_mode"]
        b = MeshBuilder()
        # No floor: the eye is above every box's floor, so it always faces away.
        boxes(b, 0.0, 0.0, 0.0, 1.0, 1.0, 0.0, 1.0, (1.0, 1.0, 1.0))
        pos, _, _, _, tris = b.unlit()
        self._vbo = ctx.buffer(pos.astype(np.float32).tobytes())
        self._ibo = ctx.buffer(tris.astype(np.uint32).tobytes())
        self._inst = ctx.buffer(reserve=64 * 32, dynamic=True)
        self._counts = ctx.buffer(reserve=64 * 8, dynamic=True)
        self._vao: moderngl.VertexArray | None = None
        self._bind()
        self._n_counts = 0

    def _bind(self) -> None:
        if self._vao is not None:
            self._vao.release()
        self._vao = self.ctx.vertex_array(
            self._prog, [(self._vbo, "3f", "in_pos"),
                         (self._inst, "4f 4f/i", "i_pose", "i_size")],
            index_buffer=self._ibo, index_element_size=4)

    def draw(self, fbo: moderngl.Framebuffer, clip: np.ndarray, placed: Placed,
             n_actors: int) -> None:
        """The two passes over the placed actors' boxes, into the frame's framebuffer (its
        colours and depth untouched)."""
        ctx = self.ctx
        inst = np.column_stack([placed.x, placed.y, placed.z, placed.yaw, placed.box_length,
                                placed.box_width, placed.height,
                                placed.rows + 1]).astype(np.float32).tobytes()
        if len(inst) > self._inst.size:
            self._inst.orphan(2 * len(inst))  # the same buffer, larger: the VAO holds
        self._inst.write(inst)
        self._n_counts = 8 * (n_actors + 1)  # two uint32 per row, and row 0 for none
        if self._n_counts > self._counts.size:
            self._counts.orphan(2 * self._n_counts)
        self._counts.clear(size=self._n_counts)
        self._counts.bind_to_storage_buffer(0)
        self._u_mvp.write(clip.T.astype(np.float32).tobytes())
        ctx.enable(moderngl.BLEND | moderngl.CULL_FACE | moderngl.DEPTH_TEST)
        ctx.blend_func = moderngl.ZERO, moderngl.ONE
        n = len(placed)
        # Tested against the frame's depth but writing none, boxes never hide each other:
        # what hides an actor is the town and the other actors' meshes. "<=": a box face
        # flush with its own mesh (a far car's body) is in front of it.
        ctx.depth_func = "<="
        fbo.depth_mask = False
        fbo.use()  # (moderngl sets the masks when a framebuffer is bound)
        self._u_mode.value = 1
        self._vao.render(moderngl.TRIANGLES, instances=n)
        ctx.disable(moderngl.DEPTH_TEST)
        self._u_mode.value = 2
        self._vao.render(moderngl.TRIANGLES, instances=n)
        ctx.disable(moderngl.BLEND)
        fbo.depth_mask = True
        fbo.use()

    def read(self, clip: np.ndarray, placed: Placed, n_actors: int, size: tuple[int, int],
             near: float) -> ActorBoxes:
        """Every actor's box and visibility after `draw` (and the frame's readback)."""
        out = empty_boxes(n_actors)
        counts = np.frombuffer(self._counts.read(self._n_counts), dtype=np.uint32)
        counts = counts.reshape(-1, 2)[1:].astype(np.int32)
        visible, full = counts[:, 0], counts[:, 1]
        rows = placed.rows
        out.box[rows] = project_boxes(clip, placed, *size, near)
        out.distance_m[rows] = placed.distance
        out.box_px[:] = full * COUNT_STEP ** 2
        out.visible_px[:] = visible * COUNT_STEP ** 2
        out.visible[:] = np.minimum(np.where(full > 0, visible / np.maximum(full, 1), 0.0),
                                    1.0)
        return out

    def release(self) -> None:
        for obj in (self._vao, self._prog, self._vbo, self._ibo, self._inst, self._counts):
            if obj is not None:
                obj.release()
