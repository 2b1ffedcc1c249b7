"""Tileable noise fields, sampled at vertices to give surfaces their texture.

The camera draws no textures: on llvmpipe a texture fetch per pixel (with mipmaps, which
distant surfaces need to not shimmer) cost more than the rest of the frame. Surface detail
is instead vertex colour: noise sampled at each vertex of finely enough tessellated
surfaces (asphalt patches, grass patches, mottled concrete, leaves). It never
aliases, because it is interpolated, not sampled per pixel.
"""

from __future__ import annotations

import numpy as np


def tileable_noise(rng: np.random.Generator, size: int, scale_px: float) -> np.ndarray:
    """Gaussian-filtered white noise, periodic in both axes, zero mean, unit std;
    `scale_px` is the feature size in grid cells."""
    white = rng.normal(size=(size, size))
    f = np.fft.fftfreq(size)
    gain = np.exp(-((f[:, None] ** 2 + f[None, :] ** 2) * (np.pi * scale_px) ** 2) / 2)
    out = np.fft.ifft2(np.fft.fft2(white) * gain).real
    out -= out.mean()
    return out / max(out.std(), 1e-9)


class NoiseField:
    """A periodic 2-D noise in world metres: features of `feature_m`, repeating every
    `period_m`. Sampling is bilinear, so the field is continuous."""

    def __init__(self, seed: int, feature_m: float, period_m: float = 256.0,
                 size: int = 128) -> None:
        rng = np.random.default_rng([seed & 0xFFFFFFFF, int(feature_m * 1000), 31])
        self.size = size
        self.cell = period_m / size
        self.field = tileable_noise(rng, size, feature_m / self.cell)

    def __call__(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        u = np.asarray(x, dtype=np.float64) / self.cell
        v = np.asarray(y, dtype=np.float64) / self.cell
        i0, j0 = np.floor(v), np.floor(u)
        fv, fu = v - i0, u - j0
        n = self.size
        i0 = i0.astype(np.int64) % n
        j0 = j0.astype(np.int64) % n
        i1, j1 = (i0 + 1) % n, (j0 + 1) % n
        f = self.field
        return (f[i0, j0] * (1 - fu) * (1 - fv) + f[i0, j1] * fu * (1 - fv)
                + f[i1, j0] * (1 - fu) * fv + f[i1, j1] * fu * fv)
