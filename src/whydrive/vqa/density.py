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
