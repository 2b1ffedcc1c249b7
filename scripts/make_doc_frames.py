"""Write docs/frames/<town>_<maneuver>.png: one camera frame per maneuver and town.

For each town and each of the five maneuvers, the first random route (seeds 0, 1, ...)
that contains the maneuver gives the frame a few metres after the maneuver begins (15 m
into a straight, so it is not the end of a curve). The frames use the "noon" preset, so
they are reproducible. Run: .venv/bin/python scripts/make_doc_frames.py [OUT_DIR]
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from PIL import Image

from whydrive.sensors import Camera
from whydrive.world.maneuver import MANEUVERS, Maneuver
from whydrive.world.route import SAMPLE_M, Route
from whydrive.world.town import Town

TOWNS = ("town01", "town02")
INTO_M = {Maneuver.GO_STRAIGHT: 15.0}
DEFAULT_INTO_M = 4.0


def maneuver_pose(town: Town, maneuver: Maneuver, into_m: float,
                  max_seed: int = 200) -> tuple[int, float, tuple[float, float, float]]:
    """(route seed, metres along the route, pose) `into_m` metres after the first start
    of `maneuver` on a random route, trying route seeds in order."""
    step = int(round(into_m / SAMPLE_M))
    for seed in range(max_seed):
        route = Route.random(town, np.random.default_rng(seed))
        m = route.maneuver
        starts = np.flatnonzero((m == maneuver.code) & (np.r_[-1, m[:-1]] != maneuver.code))
        for i in starts:
            j = i + step
            if j < len(m) and np.all(m[i:j + 1] == maneuver.code):
                return seed, float(route.s[j]), (float(route.x[j]), float(route.y[j]),
                                                 float(route.heading[j]))
    raise ValueError(f"no route of {town.name} has {into_m} m of {maneuver.value}")


def main(out_dir: str = "docs/frames") -> list[Path]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name in TOWNS:
        town = Town.named(name)
        with Camera(town, appearance="noon") as cam:
            for man in MANEUVERS:
                seed, at_m, pose = maneuver_pose(town, man, INTO_M.get(man, DEFAULT_INTO_M))
                path = out / f"{name}_{man.value}.png"
                Image.fromarray(cam.render(*pose)).save(path)
                written.append(path)
                print(f"{path}: route seed {seed}, {at_m:.1f} m, pose "
                      f"({pose[0]:.1f}, {pose[1]:.1f}, {pose[2]:.2f})")
    return written


if __name__ == "__main__":
    main(*sys.argv[1:2])
