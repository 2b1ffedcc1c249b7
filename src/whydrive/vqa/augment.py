"""Training-time augmentation of the frames a VQA model learns from (issue 18): colour
jitter, a crop, blur and JPEG, each drawn per (variant, frame). The `strong` style adds
what a real camera does that the renderer does not: haze toward a pale sky (CARLA's
frames are low in contrast), a white balance off by up to a tenth per channel, a gamma
and sensor noise.

The encoders are frozen and their features cached (`whydrive.vqa.data.FeatureCache`), so
an augmented frame is a cache entry of its own, keyed `aug<j>:<frame>|<image>`: variant j of
`frame`'s draw applied to `image`. A question's frame and its previous frame are keyed with
the same `frame`, so both get the same jitter and crop (a crop that differed between them
would read as motion). Training picks one variant per frame and epoch (0: the frame as it
is; `TrainConfig.augment`), validation and evaluation never augment.
"""

from __future__ import annotations

import io
import zlib
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from PIL import Image, ImageFilter

PREFIX = "aug"
STYLES = ("basic", "strong")
"""`basic`: colour jitter, crop, blur, JPEG. `strong`: those (the same draws) and haze,
white balance, gamma and noise."""
STYLE_TAGS = {"basic": "", "strong": "s"}
"""Each style's letters in a cache key after `PREFIX` (basic's keys predate the styles)."""


class AugKey(NamedTuple):
    variant: int
    crop: bool
    frame: str
    image: str
    style: str = "basic"


def augment_key(variant: int, frame: str, image: str, crop: bool = True,
                style: str = "basic") -> str:
    """The cache key of `image` under variant `variant` (>= 1) of `frame`'s draw; without
    `crop` (models that point at boxes in the frame) the window stays the whole frame."""
    if variant < 1:
        raise ValueError(f"augmentation variant must be 1 or more, got {variant}")
    if style not in STYLES:
        raise ValueError(f"augmentation style is {style!r}, expected one of {STYLES}")
    tag = STYLE_TAGS[style]
    return f"{PREFIX}{tag}{variant}{'' if crop else 'n'}:{frame}|{image}"


def parse_key(key: str) -> AugKey | None:
    """(variant, crop, frame, image, style) of an augmented key, None for any other key."""
    if not key.startswith(PREFIX):
        return None
    head, _, rest = key.partition(":")
    frame, sep, image = rest.partition("|")
    tag = head[len(PREFIX):]
    style = next((s for s, letters in STYLE_TAGS.items() if letters and tag.startswith(letters)),
                 "basic")
    tag = tag.removeprefix(STYLE_TAGS[style])
    crop = not tag.endswith("n")
    tag = tag if crop else tag[:-1]
    if not tag.isdigit() or not sep:
        return None
    return AugKey(int(tag), crop, frame, image, style)


@dataclass(frozen=True)
class Draw:
    """One variant's augmentation of one frame."""

    brightness: float
    contrast: float
    saturation: float
    crop: tuple[float, float, float, float]
    """Left, top, right, bottom of the kept window, as fractions of the frame."""
    blur_px: float
    jpeg_quality: int | None
    haze: float = 0.0
    """Share of each pixel replaced by `haze_rgb` (airlight), 0 to 0.4."""
    haze_rgb: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gains: tuple[float, float, float] = (1.0, 1.0, 1.0)
    """White balance: each channel's gain."""
    gamma: float = 1.0
    noise_sd: float = 0.0
    """Sensor noise, in 8-bit levels (drawn from `noise_seed`)."""
    noise_seed: int = 0

    @classmethod
    def of(cls, variant: int, frame: str, crop: bool = True, style: str = "basic") -> Draw:
        rng = np.random.default_rng([zlib.crc32(frame.encode()), variant])
        b, c, s = (float(v) for v in rng.uniform([0.65, 0.7, 0.5], [1.35, 1.3, 1.5]))
        if crop:
            keep = float(rng.uniform(0.85, 1.0))
            x0, y0 = (float(v) for v in rng.uniform(0.0, 1.0 - keep, 2))
            window = (x0, y0, x0 + keep, y0 + keep)
        else:
            rng.uniform(size=3)  # the same stream either way
            window = (0.0, 0.0, 1.0, 1.0)
        blur = float(rng.uniform(0.5, 1.8)) if rng.uniform() < 0.3 else 0.0
        jpeg = int(rng.integers(30, 91)) if rng.uniform() < 0.3 else None
        if style == "basic":
            return cls(b, c, s, window, blur, jpeg)
        # The strong style's own draws come after basic's, so its jitter, window, blur
        # and JPEG are basic's for the same (variant, frame).
        haze = float(rng.uniform(0.05, 0.4)) if rng.uniform() < 0.5 else 0.0
        airlight = rng.uniform(170.0, 235.0) + rng.uniform(-8.0, 8.0, 3)
        gains = rng.uniform(0.9, 1.1, 3)
        gamma = float(np.exp(rng.uniform(np.log(0.75), np.log(1.35))))
        noise = float(rng.uniform(2.0, 7.0)) if rng.uniform() < 0.4 else 0.0
        return cls(b, c, s, window, blur, jpeg, haze,
                   tuple(float(v) for v in airlight), tuple(float(v) for v in gains),
                   gamma, noise, int(rng.integers(2**31)))

    def channel_tables(self) -> np.ndarray:
        """(3, 256) uint8: each channel's level after white balance, gamma and haze."""
        v = np.arange(256, dtype=np.float64)[None, :] * np.asarray(self.gains)[:, None]
        v = 255.0 * (np.clip(v, 0, 255) / 255.0) ** self.gamma
        v = v * (1.0 - self.haze) + np.asarray(self.haze_rgb)[:, None] * self.haze
        return np.clip(np.rint(v), 0, 255).astype(np.uint8)

    def apply(self, image: np.ndarray) -> np.ndarray:
        h, w = image.shape[:2]
        # Brightness b, contrast c about the frame's mean and saturation s about each
        # pixel's grey are linear: s c b x + (1 - s) c b grey(x) + (1 - c) b mean, one
        # 3x3 product instead of a dozen passes over the frame.
        b, c, s = self.brightness, self.contrast, self.saturation
        x = image.reshape(-1, 3).astype(np.float32)
        m = np.full((3, 3), (1.0 - s) * c * b / 3.0, np.float32)
        m[np.diag_indices(3)] += s * c * b
        f = x @ m + np.float32((1.0 - c) * b * float(image.mean()))
        u8 = np.clip(np.rint(f), 0, 255).astype(np.uint8).reshape(h, w, 3)
        if (self.gains, self.gamma, self.haze) != ((1.0, 1.0, 1.0), 1.0, 0.0):
            # White balance, gamma and haze act on each channel's level alone: one lookup
            # table per channel instead of three passes over the frame in float.
            lut = self.channel_tables()
            u8 = np.stack([lut[c][u8[..., c]] for c in range(3)], axis=2)
        im = Image.fromarray(u8)
        if self.crop != (0.0, 0.0, 1.0, 1.0):
            x0, y0, x1, y1 = self.crop
            im = im.resize((w, h), Image.Resampling.BILINEAR,
                           box=(x0 * w, y0 * h, x1 * w, y1 * h))
        if self.blur_px > 0:
            im = im.filter(ImageFilter.GaussianBlur(self.blur_px))
        if self.noise_sd > 0:
            rng = np.random.default_rng(self.noise_seed)
            n = rng.standard_normal((h, w, 1), dtype=np.float32) * self.noise_sd
            n = np.asarray(im, np.int16) + np.rint(n).astype(np.int16)
            im = Image.fromarray(np.clip(n, 0, 255).astype(np.uint8))
        if self.jpeg_quality is not None:
            buf = io.BytesIO()
            im.save(buf, format="JPEG", quality=self.jpeg_quality)
            im = Image.open(io.BytesIO(buf.getvalue())).convert("RGB")
        return np.asarray(im)
