"""Prints JSON: where the scene explainer's cause answers fail to follow a removed cause,
read from a `whydrive vqa faithfulness --protocol scene` report and the drives it ran on.

- red lights: the share of answers that change when the light turns green, by the height of
  the light's head in the frame (`light_y1 - light_y0`, px) and by the distance to the stop
  line; with `--other-red-heads`, also by how squarely another light's red or amber head
  faces the camera (below);
- lead cars whose hazard was wider than the car (`also_removed` > 0, a queue): how many,
  and the share of answers that change.

Each junction gives one approach green at a time, so a light switched green leaves the
cross street's lights red, and the next junction's keep their own state; their heads can
face the camera, and a flat emissive lamp stays lit up to 90 degrees off its axis. With
`--other-red-heads` every red-light frame's episode is replayed from its seed (the env and
the driver, no camera; `vqa.counterfactual.replayed`) and each other head within the
camera's field of view and `LIGHT_DRAW_M` is scored by the cosine between its lamps' facing
and the direction to the camera; a frame is binned by its most squarely facing one (-1:
none in view).

    python benchmarks/faithfulness_misses.py R [--other-red-heads]   (R: the report's --out)
"""

import argparse
import itertools
import json
import math
from pathlib import Path

import pandas as pd

from whydrive.drivelog.reader import DriveLog

HEAD_PX = (0, 10, 20, 40, 1000)
STOP_M = (-1, 2, 5, 10, 20, 60)
FACING = (-1.01, 0.0, 0.5, 0.8, 1.0)
"""Bins of the most squarely facing other red head's cosine; at or below 0 none faces the
camera."""


def _binned(df: pd.DataFrame, col: str, edges) -> list[dict]:
    out = []
    for lo, hi in itertools.pairwise(edges):
        g = df[(df[col] > lo) & (df[col] <= hi)]
        if len(g):
            out.append({"from": lo, "to": hi, "frames": len(g),
                        "changed": round(float(g["changed"].mean()), 3)})
    return out


def other_red_heads(drive: str, episode: int, own_light: dict[int, int]) -> dict[int, float]:
    """{frame: the largest facing cosine of a red or amber head in view, not of the frame's
    own light `own_light[frame]`} for one episode of a traffic drive (-1.0: none)."""
    from whydrive.drivelog.drive_config import drive_config_of, env_config_of, make_policy
    from whydrive.env.town_env import TownDriveEnv
    from whydrive.sensors.actors import LIGHT_DRAW_M
    from whydrive.sensors.camera import FOV_DEG
    from whydrive.sensors.light_layout import LightLayout
    from whydrive.vqa.counterfactual import replayed
    from whydrive.world.town import Town

    cfg = drive_config_of(DriveLog(drive).info, where=f"{drive}: meta config")
    town = Town.named(cfg.town)
    env = TownDriveEnv(town, env_config_of(cfg))
    policy, reset = make_policy(cfg)(env.config)
    half_fov = math.radians(FOV_DEG) / 2
    out, lay = {}, None
    try:
        for f, _, info in replayed(env, policy, reset, cfg.episode_seed(episode),
                                   max(1, round(30 / cfg.fps)), own_light):
            ex, ey, yaw = info["x"], info["y"], info["yaw"]
            lights = env.traffic.lights()
            if lay is None:  # the heads the camera draws; they never move, states change
                lay = LightLayout.of(town, lights, ())
            best = -1.0
            for h, k in enumerate(lay.light):
                if k == own_light[f] or lights[k].state not in ("r", "y"):
                    continue
                m = lay.centres[h, 1]
                d = math.hypot(m[0] - ex, m[1] - ey)
                bearing = math.remainder(math.atan2(m[1] - ey, m[0] - ex) - yaw, 2 * math.pi)
                if 1.0 < d <= LIGHT_DRAW_M and abs(bearing) <= half_fov:
                    facing = (math.cos(lay.yaw[h]), math.sin(lay.yaw[h]))
                    best = max(best, (facing[0] * (ex - m[0]) + facing[1] * (ey - m[1])) / d)
            out[f] = best
    finally:
        env.close()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("report", type=Path)
    ap.add_argument("--other-red-heads", action="store_true",
                    help="replay the red-light frames' episodes and bin them by the other red "
                         "heads that face the camera")
    a = ap.parse_args()
    f = pd.read_csv(a.report / "frames.csv")
    f = f[f["changed"].notna()]
    f["changed"] = f["changed"].astype(bool)
    tables, rows = {}, []
    for r in f.itertuples():
        key = (r.drive, r.episode)
        if key not in tables:
            tables[key] = DriveLog(r.drive).table(r.episode).set_index("frame")
        t = tables[key].loc[r.frame]
        rows.append({"head_px": float(t["light_y1"] - t["light_y0"]),
                     "stop_line_m": float(t["stop_line_m"]), "light_id": int(t["light_id"])})
    f = pd.concat([f.reset_index(drop=True), pd.DataFrame(rows)], axis=1)
    red = f[f["cause"] == "red_light"].copy()
    queue = f[(f["cause"] == "lead_car") & (f["also_removed"] > 0)]
    out = {"report": str(a.report),
           "red_light": {"frames": len(red), "changed": round(float(red["changed"].mean()), 3),
                         "by_head_px": _binned(red, "head_px", HEAD_PX),
                         "by_stop_line_m": _binned(red, "stop_line_m", STOP_M)},
           "lead_car_queues": {"frames": len(queue),
                               "changed": round(float(queue["changed"].mean()), 3)
                               if len(queue) else None}}
    if a.other_red_heads:
        facing = {}
        for (drive, ep), g in red.groupby(["drive", "episode"], sort=False):
            got = other_red_heads(drive, int(ep), dict(zip(g["frame"], g["light_id"],
                                                           strict=True)))
            facing.update({i: got.get(fr, -1.0) for i, fr in zip(g.index, g["frame"],
                                                                 strict=True)})
        red["other_red_facing"] = pd.Series(facing)
        out["red_light"]["by_other_red_head_facing"] = _binned(red, "other_red_facing", FACING)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
