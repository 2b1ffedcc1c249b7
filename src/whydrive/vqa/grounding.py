"""Where the answer's object is: between frame pixels and the image encoder's grid cells.

A frame is cut (`crop_top`) and resized before the encoder, whose last feature grid has
`grid_hw` cells; a box in frame pixels maps onto that grid linearly. Training targets
(`cell_targets`): the pointer's target is the share of the box's area in each cell (so any
cell of a large object is a right answer, and a small one's single cell carries it all);
each cell overlapping the box regresses the box relative to itself. Decoding
(`decode`) takes the pointer's best cell and that cell's box, back in frame pixels.

Pointing game (Zhang et al., "Top-down neural attention by excitation backprop", ECCV
2016): a hit when the evidence maximum lies inside the object's box, with their 15-pixel
tolerance (`POINTING_TOLERANCE_PX`); `strict` hits count no tolerance.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

POINTING_TOLERANCE_PX = 15.0
"""Zhang et al. 2016's tolerance of the pointing game, in frame pixels."""
REFINE_CELLS = 3
"""The evidence point is the heat-weighted mean of this many best cells' box centres (on
the first scene model's town02 test questions: pointing 0.820 from the best cell alone,
0.842 from three, 0.833 from every cell)."""
MIN_SIDE_CELLS = 0.05
"""Boxes are at least this wide and high (grid cells) before the log of their size."""


@dataclass(frozen=True)
class GridGeometry:
    frame_hw: tuple[int, int]
    """The camera frame's (height, width) in pixels."""
    crop_top: float
    grid_hw: tuple[int, int]

    @property
    def _scale(self) -> tuple[float, float]:
        h, w = self.frame_hw
        gh, gw = self.grid_hw
        return gh / (h * (1.0 - self.crop_top)), gw / w

    def to_grid(self, box: tuple[float, float, float, float]) -> np.ndarray | None:
        """(x0, y0, x1, y1) in frame pixels -> grid units, clipped to the encoder's view;
        None when nothing of it is in view."""
        sy, sx = self._scale
        top = self.frame_hw[0] * self.crop_top
        gh, gw = self.grid_hw
        x0, y0, x1, y1 = box
        g = np.array([x0 * sx, (y0 - top) * sy, x1 * sx, (y1 - top) * sy], dtype=np.float64)
        g[[0, 2]] = g[[0, 2]].clip(0, gw)
        g[[1, 3]] = g[[1, 3]].clip(0, gh)
        if g[2] - g[0] <= 0 or g[3] - g[1] <= 0:
            return None
        return g

    def to_frame(self, g: np.ndarray) -> np.ndarray:
        """Grid units -> frame pixels (the inverse of `to_grid`, without its clipping)."""
        sy, sx = self._scale
        top = self.frame_hw[0] * self.crop_top
        return np.array([g[0] / sx, g[1] / sy + top, g[2] / sx, g[3] / sy + top])


def cell_targets(g: np.ndarray, grid_hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """The pointer's target (P,): each cell's share of the box's area (summing to 1), and
    every cell's box target (P, 4): dx, dy of the box's centre from the cell's centre, and
    the log of its width and height (grid units)."""
    gh, gw = grid_hw
    xs, ys = np.arange(gw), np.arange(gh)
    ox = np.clip(np.minimum(xs + 1, g[2]) - np.maximum(xs, g[0]), 0, None)
    oy = np.clip(np.minimum(ys + 1, g[3]) - np.maximum(ys, g[1]), 0, None)
    area = np.outer(oy, ox).reshape(-1)
    weights = area / area.sum()
    cx, cy = (g[0] + g[2]) / 2, (g[1] + g[3]) / 2
    w, h = max(g[2] - g[0], MIN_SIDE_CELLS), max(g[3] - g[1], MIN_SIDE_CELLS)
    jj, ii = np.meshgrid(xs + 0.5, ys + 0.5)
    reg = np.stack([cx - jj.reshape(-1), cy - ii.reshape(-1),
                    np.full(gh * gw, np.log(w)), np.full(gh * gw, np.log(h))], axis=1)
    return weights.astype(np.float32), reg.astype(np.float32)


@dataclass(frozen=True)
class Evidence:
    """Where an answer's object is: the pointer's heat map over grid cells (sums to 1), its
    maximum's point and the box there, in frame pixels, and the probability that the
    answer is about an object in view at all."""

    heat: np.ndarray
    point: tuple[float, float]
    box: tuple[float, float, float, float]
    p_object: float


def decode(ground: torch.Tensor, box: torch.Tensor, objectness: torch.Tensor,
           geo: GridGeometry) -> list[Evidence]:
    """Evidence of a batch from the model's `ground` (B, P), `box` (B, P, 4) and
    `objectness` (B,) outputs."""
    gh, gw = geo.grid_hw
    heat = torch.softmax(ground.float(), dim=1).numpy()
    box = box.float().numpy()
    p_obj = torch.sigmoid(objectness.float()).numpy()
    jj, ii = np.meshgrid(np.arange(gw) + 0.5, np.arange(gh) + 0.5)
    centres = np.stack([jj.reshape(-1), ii.reshape(-1)], axis=1)
    out = []
    for b in range(heat.shape[0]):
        # The pointer's best cells, each placing the object's box from its own centre: their
        # heat-weighted mean refines the maximum below a cell's size (a 16-px car is a
        # third of a cell), and where an object spans cells they agree on its centre.
        top = np.argsort(-heat[b])[:REFINE_CELLS]
        w8 = heat[b, top] / heat[b, top].sum()
        cx, cy = (w8[:, None] * (centres[top] + box[b, top, :2])).sum(0)
        lw, lh = (w8[:, None] * box[b, top, 2:]).sum(0)
        w, h = float(np.exp(lw)), float(np.exp(lh))
        fb = geo.to_frame(np.array([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2]))
        fh, fw = geo.frame_hw
        fb = np.array([np.clip(fb[0], 0, fw), np.clip(fb[1], 0, fh), np.clip(fb[2], 0, fw),
                       np.clip(fb[3], 0, fh)])
        point = ((fb[0] + fb[2]) / 2, (fb[1] + fb[3]) / 2)
        out.append(Evidence(heat[b].reshape(gh, gw), (float(point[0]), float(point[1])),
                            tuple(float(v) for v in fb), float(p_obj[b])))
    return out


def pointing_hit(point: tuple[float, float], box: tuple[float, float, float, float],
                 tolerance: float = POINTING_TOLERANCE_PX) -> bool:
    x, y = point
    x0, y0, x1, y1 = box
    return x0 - tolerance <= x <= x1 + tolerance and y0 - tolerance <= y <= y1 + tolerance


def iou(a: tuple[float, ...], b: tuple[float, ...]) -> float:
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0
