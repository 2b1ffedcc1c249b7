"""Recording throughput on this machine: frames/s of the same drive recorded by 1 and by 2
local worker processes and by Ray with 2 CPUs, in one run, with ratios against the local
2-worker figure (issue 20's bar: Ray within 15% of it). Each repeat records the drive anew
into a temporary directory for every mode (in turn, so background load falls on all alike)
and checks that the three drives are the same bytes; figures are medians over repeats.

    python benchmarks/ray_scale.py [--episodes 20] [--repeats 3]

Ray's time includes starting a local Ray (about 5 s here), as a user's `--ray auto` pays it.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

from whydrive.drivelog.record import DriveConfig, record_drives


def files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--town", default="town01")
    ap.add_argument("--traffic", default="none")
    a = ap.parse_args()
    cfg = DriveConfig(town=a.town, driver="expert", routes=a.episodes, seed=2020, fps=10,
                      route_max_m=600.0, traffic=a.traffic)
    modes = {"local_1": dict(workers=1), "local_2": dict(workers=2), "ray_2": dict(ray="auto")}
    rates: dict[str, list[float]] = {m: [] for m in modes}
    identical = []
    load = [round(os.getloadavg()[0], 2)]
    frames = 0
    for _ in range(a.repeats):
        with tempfile.TemporaryDirectory(prefix="whydrive-ray-scale-") as tmp:
            got = {}
            for mode, kw in modes.items():
                out = Path(tmp) / mode
                t0 = time.perf_counter()
                res = record_drives(cfg, out, progress=False, **kw)
                rates[mode].append(res["frames"] / (time.perf_counter() - t0))
                frames = res["frames"]
                got[mode] = files(out)
            identical.append(got["local_1"] == got["local_2"] == got["ray_2"])
    load.append(round(os.getloadavg()[0], 2))
    med = {m: round(statistics.median(r), 1) for m, r in rates.items()}
    print(json.dumps({
        "frames_per_s": med, "runs": {m: [round(x, 1) for x in r] for m, r in rates.items()},
        "ray_over_local_2": round(med["ray_2"] / med["local_2"], 3),
        "local_2_over_local_1": round(med["local_2"] / med["local_1"], 3),
        "identical_drives": identical, "episodes": a.episodes, "frames": frames,
        "config": {"town": cfg.town, "driver": cfg.driver, "fps": cfg.fps,
                   "route_max_m": cfg.route_max_m, "traffic": cfg.traffic,
                   "size": [cfg.width, cfg.height]},
        "cpus": os.cpu_count(), "load_average_1m": load, "repeats": a.repeats}))


if __name__ == "__main__":
    main()
