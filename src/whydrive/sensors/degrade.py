"""What the sensor and its storage do to a rendered frame: resampling from the size it was
rendered at, slight motion blur, JPEG compression (issue 18: CARLA's frames come at
1038x780 as well as 640x480, and compressed).

The look (`Appearance.render_size`, `motion_blur`, `jpeg_quality`) says how much of each;
the recorder renders at `render_size`, renders the previous tick's pose as well where there
is blur, and hands both here.
"""

from __future__ import annotations

import io

import numpy as np
from PIL import Image

from whydrive.sensors.appearance import Appearance


def render_size(look: Appearance, size: tuple[int, int]) -> tuple[int, int]:
    """(width, height) to render at for frames of `size`."""
    return tuple(int(v) for v in look.render_size) if look.render_size else size


def finish_frame(image: np.ndarray, look: Appearance, size: tuple[int, int],
                 previous: np.ndarray | None = None) -> np.ndarray:
    """The frame as stored: `image` (rendered at `render_size(look, size)`) blended with
    `previous` (the same scene from the previous tick's pose) by `look.motion_blur`,
    resampled to `size` (width, height) and passed through a JPEG of `look.jpeg_quality`.
    A look with none of these returns `image` itself."""
    out = image
    if look.motion_blur > 0 and previous is not None:
        w = look.motion_blur
        out = np.rint((1.0 - w) * out.astype(np.float32)
                      + w * previous.astype(np.float32)).astype(np.uint8)
    if (out.shape[1], out.shape[0]) != tuple(size):
        # Area-averaging, as a camera's larger frame shrunk for a model would be.
        out = np.asarray(Image.fromarray(out).resize(tuple(size), Image.Resampling.BOX))
    if look.jpeg_quality is not None:
        buf = io.BytesIO()
        Image.fromarray(out).save(buf, format="JPEG", quality=int(look.jpeg_quality))
        out = np.asarray(Image.open(io.BytesIO(buf.getvalue())).convert("RGB"))
    return out


def scale_boxes(box: np.ndarray, rendered: tuple[int, int], size: tuple[int, int]
                ) -> np.ndarray:
    """Frame boxes (n, 4: x0, y0, x1, y1) of a frame rendered at `rendered` in pixels of
    the frame resampled to `size`."""
    if tuple(rendered) == tuple(size):
        return box
    sx, sy = size[0] / rendered[0], size[1] / rendered[1]
    return box * np.array([sx, sy, sx, sy])
