"""Training-time augmentation of the frames a VQA model learns from (issue 18): colour
jitter, a crop, blur and JPEG, each drawn per (variant, frame).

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

import numpy as np
from PIL import Image, ImageFilter

PREFIX = "aug"


def augment_key(variant: int, frame: str, image: str, crop: bool = True) -> str:
    """The cache key of `image` under variant `variant` (>= 1) of `frame`'s draw; without
    `crop` (models that point at boxes in the frame) the window stays the whole frame."""
    if variant < 1:
        raise ValueError(f"augmentation variant must be 1 or more, got {variant}")
    return f"{PREFIX}{variant}{'' if crop else 'n'}:{frame}|{image}"


def parse_key(key: str) -> tuple[int, bool, str, str] | None:
    """(variant, crop, frame, image) of an augmented key, None for any other key."""
    if not key.startswith(PREFIX):
        return None
    head, _, rest = key.partition(":")
    frame, sep, image = rest.partition("|")
    tag = head[len(PREFIX):]
    crop = not tag.endswith("n")
    tag = tag if crop else tag[:-1]
    if not tag.isdigit() or not sep:
        return None
    return int(tag), crop, frame, image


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

    @classmethod
    def of(cls, variant: int, frame: str, crop: bool = True) -> Draw:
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
        return cls(b, c, s, window, blur, jpeg)

    def apply(self, image: np.ndarray) -> np.ndarray:
        h, w = image.shape[:2]
        f = image.astype(np.float32)
        f = f * self.brightness
        mean = f.mean()
        f = (f - mean) * self.contrast + mean
        grey = f.mean(axis=2, keepdims=True)
        f = (f - grey) * self.saturation + grey
        im = Image.fromarray(np.clip(np.rint(f), 0, 255).astype(np.uint8))
        if self.crop != (0.0, 0.0, 1.0, 1.0):
            x0, y0, x1, y1 = self.crop
            im = im.resize((w, h), Image.Resampling.BILINEAR,
                           box=(x0 * w, y0 * h, x1 * w, y1 * h))
        if self.blur_px > 0:
            im = im.filter(ImageFilter.GaussianBlur(self.blur_px))
        if self.jpeg_quality is not None:
            buf = io.BytesIO()
            im.save(buf, format="JPEG", quality=self.jpeg_quality)
            im = Image.open(io.BytesIO(buf.getvalue())).convert("RGB")
        return np.asarray(im)
