"""What the sensor does to a frame: resampling, motion blur, JPEG (issue 18)."""

from __future__ import annotations

import dataclasses

import numpy as np

from whydrive.sensors.appearance import Appearance
from whydrive.sensors.degrade import finish_frame, render_size, scale_boxes


def _frame(w: int, h: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    ramp = np.linspace(0, 255, w)[None, :, None] * np.ones((h, 1, 3))
    return np.clip(ramp + rng.normal(0, 4, (h, w, 3)), 0, 255).astype(np.uint8)


def test_a_plain_look_leaves_the_frame_alone() -> None:
    img = _frame(64, 48)
    noon = Appearance.preset("noon")
    assert render_size(noon, (64, 48)) == (64, 48)
    assert finish_frame(img, noon, (64, 48), previous=_frame(64, 48, 1)) is img


def test_render_size_blur_and_jpeg() -> None:
    look = dataclasses.replace(Appearance.preset("noon"), render_size=(1038, 780),
                               motion_blur=0.4, jpeg_quality=40)
    assert render_size(look, (640, 480)) == (1038, 780)
    big, prev = _frame(1038, 780), _frame(1038, 780, 1)[:, ::-1]
    out = finish_frame(big, look, (640, 480), previous=prev)
    assert out.shape == (480, 640, 3) and out.dtype == np.uint8
    # Blur pulls the left-to-right ramp towards its mirror image: the ends meet halfway.
    left, right = out[:, :20].mean(), out[:, -20:].mean()
    assert 0.2 * 255 < left < 0.5 * 255 and 0.5 * 255 < right < 0.8 * 255
    # JPEG at quality 40 changes pixels, but only a little.
    no_jpeg = finish_frame(big, dataclasses.replace(look, jpeg_quality=None), (640, 480), prev)
    d = np.abs(out.astype(int) - no_jpeg.astype(int))
    assert d.mean() > 0.3 and d.mean() < 8
    box = np.array([[519.0, 390.0, 1038.0, 780.0]])
    assert np.allclose(scale_boxes(box, (1038, 780), (640, 480)), [[320, 240, 640, 480]])


def test_wide_looks_draw_the_sensor_too() -> None:
    looks = [Appearance.wide(s) for s in range(200)]
    big = sum(lk.render_size == (1038, 780) for lk in looks)
    jpeg = [lk.jpeg_quality for lk in looks if lk.jpeg_quality is not None]
    blur = [lk.motion_blur for lk in looks if lk.motion_blur > 0]
    shadows = sum(lk.shadows for lk in looks)
    assert 70 < big < 130 and 90 < len(jpeg) < 150 and 35 < len(blur) < 85
    assert 125 < shadows < 175
    assert min(jpeg) >= 30 and max(jpeg) <= 95 and min(blur) >= 0.15 and max(blur) <= 0.45
