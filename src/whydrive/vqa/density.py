"""Object density: where each countable object of a frame is, as a map over grid cells.

The count questions ("How many cars can you see?") were learnt from their answers alone,
and the model counted poorly (count family 0.420 on runs/scene-ds9's test split, one car
told from two about as often as not): softmax attention averages the cells it reads, and
a head that must infer from four answer words that each car is a unit has little to go
on. Counting by density estimation (Lempitsky and Zisserman, "Learning to count objects in
images", NeurIPS 2010) supervises every cell instead: each object puts a mass of one on
the cells its box covers (by area share), a per-cell head learns that map from the frame's
features alone, and the map's sum per kind is a count the answer head reads beside the
attention. The dataset's `objects.json` (`dataset.scene_build.write_objects`) gives the
very objects the count questions count.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from whydrive.dataset.scene_build import OBJECTS_FILE, OBJECTS_FORMAT
from whydrive.vqa.grounding import GridGeometry, cell_targets

DENSITY_KINDS: dict[str, tuple[str, ...]] = {"car": ("car", "parked_car"),
                                             "pedestrian": ("pedestrian",)}
"""The density maps and the object kinds each sums: what the count questions count
(`dataset.scene.questions`: cars with parked cars, pedestrians)."""

Box = tuple[float, float, float, float]


def read_objects(root: str | Path) -> dict[str, list[tuple[int, Box]]]:
    """A dataset's objects by image path: (density map index, box) for each object of a
    `DENSITY_KINDS` kind with a box. Raises ValueError naming the file where it is missing
    or malformed."""
    path = Path(root) / OBJECTS_FILE
    if not path.exists():
        raise ValueError(f"{path}: no such file; an object-density model needs a scene "
                         f"dataset built with its objects (`dataset build --protocol scene`)")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not JSON ({e.msg} at line {e.lineno})") from None
    if not isinstance(data, dict) or data.get("format") != OBJECTS_FORMAT or \
            not isinstance(data.get("frames"), dict):
        raise ValueError(f"{path}: field format is not {OBJECTS_FORMAT!r} with a frames "
                         f"table; expected a scene dataset's objects file")
    index = {k: i for i, kinds in enumerate(DENSITY_KINDS.values()) for k in kinds}
    out: dict[str, list[tuple[int, Box]]] = {}
    for image, objs in data["frames"].items():
        row = []
        for o in objs:
            try:
                kind, box = o["kind"], o["box"]
            except (TypeError, KeyError):
                raise ValueError(f"{path}: frame {image}: an object without kind and box; "
                                 f"expected {{kind, id, box}}") from None
            if kind in index and box is not None:
                if len(box) != 4:
                    raise ValueError(f"{path}: frame {image}: box {box!r}, expected "
                                     f"x0, y0, x1, y1")
                row.append((index[kind], tuple(float(v) for v in box)))
        out[image] = row
    return out


def density_target(objects: list[tuple[int, Box]], geometry: GridGeometry,
                   mirrored: bool = False) -> np.ndarray:
    """The density maps' target (kinds, P) of one frame: each object's unit mass spread
    over the cells its box covers by area share. An object wholly outside the encoder's
    view (above the crop) adds nothing: the model cannot see it either."""
    gh, gw = geometry.grid_hw
    out = np.zeros((len(DENSITY_KINDS), gh * gw), np.float32)
    w = geometry.frame_hw[1]
    for k, box in objects:
        if mirrored:
            box = (w - box[2], box[1], w - box[0], box[3])
        g = geometry.to_grid(box)
        if g is not None:
            out[k] += cell_targets(g, geometry.grid_hw)[0]
    return out


def listed_counts(objects: dict[str, list[tuple[int, Box]]], images: list[str]) -> np.ndarray:
    """(len(images), kinds): how many objects of each `DENSITY_KINDS` kind `objects`
    (`read_objects`) lists for each image."""
    return np.array([[sum(k == j for k, _ in objects[im]) for j in range(len(DENSITY_KINDS))]
                     for im in images]).reshape(-1, len(DENSITY_KINDS))


class DensityHead(nn.Sequential):
    """The density maps from cells' features (B, D, P) -> (B, kinds, P), each cell's
    expected number of each `DENSITY_KINDS` kind (softplus). Kernel 1: two 1x1 layers, each
    cell alone; kernel 3: two 3x3 convolutions over the `cells_hw` grid first, so that a
    cell sees its neighbours (how far an object it is part of extends)."""

    def __init__(self, channels: int, kernel: int, cells_hw: tuple[int, int]) -> None:
        if kernel == 1:
            layers = [nn.Conv1d(channels, channels // 2, 1), nn.ReLU(),
                      nn.Conv1d(channels // 2, len(DENSITY_KINDS), 1)]
        elif kernel == 3:
            layers = [nn.Conv2d(channels, 64, 3, padding=1), nn.ReLU(),
                      nn.Conv2d(64, 64, 3, padding=1), nn.ReLU(),
                      nn.Conv2d(64, len(DENSITY_KINDS), 1)]
        else:
            raise ValueError(f"density_kernel is {kernel}, expected 1 or 3")
        super().__init__(*layers)
        self.kernel, self.cells_hw = kernel, tuple(cells_hw)
        # Start near nothing counted (softplus(-4) ~ 0.02 a cell, ~9 over 448 cells).
        nn.init.constant_(self[-1].bias, -4.0)

    def forward(self, cells: torch.Tensor) -> torch.Tensor:
        if self.kernel == 1:
            return F.softplus(super().forward(cells))
        b, d, _ = cells.shape
        return F.softplus(torch.flatten(super().forward(cells.view(b, d, *self.cells_hw)), 2))


def density_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Density maps (N, kinds, P) against their targets: each cell's squared error summed
    over the grid (where the objects are), plus each kind's count's smooth L1 (how many)."""
    return ((pred - target) ** 2).sum(2).mean() + F.smooth_l1_loss(pred.sum(2), target.sum(2))


def count_scores(got: np.ndarray, want: np.ndarray) -> dict[str, dict[str, float]]:
    """Per kind, the maps' sums `got` (N, kinds) against the counts `want` (N, kinds): the
    mean count, the mean absolute error, and how often the rounded sum is the count, capped
    as the count questions cap it ("3 or more") and exactly."""
    out = {}
    for j, kind in enumerate(DENSITY_KINDS):
        g, w = got[:, j], np.rint(want[:, j])
        r = np.rint(g)
        n = len(g)
        out[kind] = {"mean_listed": float(w.mean()) if n else 0.0,
                     "mae": float(np.abs(g - w).mean()) if n else 0.0,
                     "capped_right": float((np.minimum(r, 3) == np.minimum(w, 3)).mean())
                     if n else 0.0,
                     "exact_right": float((r == w).mean()) if n else 0.0}
    return out
