"""Where each traffic light's head is in a frame, and how many of its lamps can be seen.

The ID pass (`whydrive.sensors.id_pass`) knows the actors; a light's head is part of the
town mesh, so it has no ID of its own. Its box is the projection of the head's housing (the
shape `town_props` builds: 0.28 m deep, 0.4 m wide, from 0.22 m above the red lamp's
centre to 0.23 m below the green one's), and a lamp counts as seen when its centre falls
inside the frame and the frame's depth there is not nearer than the lamp itself: nothing
(a truck, a tree, a building) stands in front of it. The depth is read back at those few
pixels only, after the frame is drawn.

A question about the colour of the light needs all three lamps seen (which lamp is lit is
the answer) and a head tall enough for a lamp to cover pixels; `whydrive.dataset.scene`
decides that from what is recorded here.
"""
from __future__ import annotations

from dataclasses import dataclass

import moderngl
import numpy as np

from whydrive.sensors.id_pass import project_boxes

HEAD_DEPTH_M = 0.28
HEAD_WIDTH_M = 0.4
HEAD_ABOVE_M = 0.22
"""The housing's top above the red (top) lamp's centre (`town_props._traffic_light`)."""
HEAD_HEIGHT_M = 1.15
LAMPS_OUT_M = 0.17
"""The lamp discs' centres in front of the head's centre (its 0.16 m plus the 1 cm the
camera draws lit lamps proud of the mesh's)."""
HIDDEN_MARGIN_M = 0.25
"""A lamp is hidden when the frame's depth at its centre is this much nearer than it: more
than its own disc and the housing behind it (a few cm), less than any real occluder."""
LIGHT_RANGE_M = 120.0
"""Lights farther than this are not looked at (the camera stops drawing their lamps lit
there, `actors.LIGHT_DRAW_M`)."""


@dataclass(frozen=True, eq=False)
class LightBoxes:
    """Every light of a frame (rows as in `Traffic.lights()`) as the camera sees it.

    `box`: (n, 4) x0, y0, x1, y1 in frame pixels of its head's housing, clipped to the frame,
    NaN where none of it is in the frame (or it is out of range); `lamps_seen`: (n,) how
    many of its three lamps are in the frame with nothing in front of them; `distance_m`:
    eye to the middle (amber) lamp."""

    box: np.ndarray
    lamps_seen: np.ndarray
    distance_m: np.ndarray

    def __len__(self) -> int:
        return len(self.box)


def no_lights(n: int = 0) -> LightBoxes:
    """The light boxes of a frame that shows none of `n` lights."""
    return LightBoxes(np.full((n, 4), np.nan, np.float32), np.zeros(n, np.int8),
                      np.full(n, np.inf, np.float32))


@dataclass(frozen=True, eq=False)
class _Heads:
    """The heads as `project_boxes` takes boxes (`id_pass.Boxes3D`): floor centre, yaw and
    size."""

    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    yaw: np.ndarray
    box_length: np.ndarray
    box_width: np.ndarray
    height: np.ndarray

    def __len__(self) -> int:
        return len(self.x)


def head_boxes(clip: np.ndarray, centres: np.ndarray, yaw: np.ndarray, width: int,
               height: int, near: float) -> np.ndarray:
    """2D boxes (n, 4) of the heads whose lamp centres are `centres` (n, 3, 3; red, amber,
    green) facing `yaw` (n,), NaN where a head is not in the frame."""
    n = len(centres)
    if not n:
        return np.zeros((0, 4))
    face = np.stack([np.cos(yaw), np.sin(yaw)], 1)
    mid = centres[:, 1, :2] - LAMPS_OUT_M * face
    top = centres[:, 0, 2] + HEAD_ABOVE_M
    heads = _Heads(mid[:, 0], mid[:, 1], top - HEAD_HEIGHT_M, yaw,
                   np.full(n, HEAD_DEPTH_M), np.full(n, HEAD_WIDTH_M),
                   np.full(n, HEAD_HEIGHT_M))
    return project_boxes(clip, heads, width, height, near)


def light_boxes(fbo: moderngl.Framebuffer, clip: np.ndarray, eye: np.ndarray,
                centres: np.ndarray, yaw: np.ndarray, size: tuple[int, int], near: float,
                far: float, light_of: np.ndarray | None = None,
                n_lights: int | None = None) -> LightBoxes:
    """The `LightBoxes` of the frame just drawn into `fbo` with clip-from-world `clip` from
    `eye`; `centres` (h, 3, 3) and `yaw` (h,) are the heads' lamps and facing, as the camera
    draws them. Reads the depth buffer at the in-frame lamp centres of heads in range. A
    light with several heads (`light_of`: each head's light, of `n_lights`) is seen as the
    best of them: most lamps seen, then the tallest box."""
    heads = _head_boxes(fbo, clip, eye, centres, yaw, size, near, far)
    if light_of is None:
        return heads
    out = no_lights(n_lights if n_lights is not None else int(light_of.max(initial=-1)) + 1)
    tall = np.nan_to_num(heads.box[:, 3] - heads.box[:, 1], nan=-1.0)
    # Worst first, so that each light is left with its best head (written last).
    for i in np.lexsort((-tall, -heads.lamps_seen.astype(np.int64)))[::-1]:
        k = light_of[i]
        out.box[k], out.lamps_seen[k] = heads.box[i], heads.lamps_seen[i]
        out.distance_m[k] = heads.distance_m[i]
    return out


def _head_boxes(fbo: moderngl.Framebuffer, clip: np.ndarray, eye: np.ndarray,
                centres: np.ndarray, yaw: np.ndarray, size: tuple[int, int], near: float,
                far: float) -> LightBoxes:
    width, height = size
    n = len(centres)
    out = no_lights(n)
    if not n:
        return out
    d = np.linalg.norm(centres[:, 1] - eye[None], axis=1)
    out.distance_m[:] = d
    near_k = np.flatnonzero(d < LIGHT_RANGE_M)
    if not len(near_k):
        return out
    box = head_boxes(clip, centres[near_k], yaw[near_k], width, height, near)
    out.box[near_k] = box
    pts = np.concatenate([centres[near_k], np.ones((len(near_k), 3, 1))], 2) @ clip.T
    w = pts[..., 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = (pts[..., 0] / w + 1) * width / 2
        v = (pts[..., 1] / w + 1) * height / 2
        inside = (w > near) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
    seen = np.zeros(inside.shape, dtype=bool)
    for i, j in zip(*np.nonzero(inside), strict=True):
        px, py = int(u[i, j]), int(v[i, j])
        raw = fbo.read(viewport=(px, py, 1, 1), attachment=-1, dtype="f4")
        depth = float(np.frombuffer(raw, dtype=np.float32)[0])
        # The depth buffer's value back to the eye's distance along the view axis (`w`).
        z_ndc = 2.0 * depth - 1.0
        dist = 2.0 * far * near / (far + near - z_ndc * (far - near))
        seen[i, j] = dist >= w[i, j] - HIDDEN_MARGIN_M
    out.lamps_seen[near_k] = seen.sum(1)
    return out
