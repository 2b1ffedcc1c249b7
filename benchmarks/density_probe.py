"""How well an object-density model's maps count, by object size, and whether a head with
spatial context counts better from the same cells (a probe).

    python benchmarks/density_probe.py --model runs/s27/dens --data runs/scene-ds9o \
        [--probe-epochs 6 --probe-frames 6000 --kernel 3]

Prints JSON: for the test split's frames (and `--train-frames` of the training split's),
per kind and minimum box area (frame pixels), the mean listed count, the maps' mean
absolute error and how often the rounded sum is the count; with `--probe-epochs` also a
fresh head (two KxK convolutions, as `--density-kernel K` builds) trained on the model's
fixed cells of `--probe-frames` training frames, scored after each epoch on the test
frames (its error with the questions' "3 or more" cap too). Seeded; the cells are computed
once from the dataset's feature cache.
"""

from __future__ import annotations

import argparse
import csv
import json
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from whydrive.vqa.checkpoint import load_checkpoint
from whydrive.vqa.density import DENSITY_KINDS, density_target, read_objects
from whydrive.vqa.evaluate import batcher_for
from whydrive.vqa.grounding import GridGeometry

AREAS = (0, 100, 200, 400, 800, 1600)


def frames(data: Path, split: str, objects: dict, n: int, seed: int) -> list[str]:
    with (data / f"{split}.csv").open() as f:
        have = sorted({r["Path"] for r in csv.DictReader(f)} & set(objects))
    return list(np.random.default_rng(seed).permutation(have)[:n])


def by_size(sums: np.ndarray, images: list[str], objects: dict) -> dict:
    out = {}
    for k, kind in enumerate(DENSITY_KINDS):
        out[kind] = {}
        for area in AREAS:
            want = np.array([sum(j == k and (b[2] - b[0]) * (b[3] - b[1]) >= area
                                 for j, b in objects[im]) for im in images])
            out[kind][str(area)] = {"mean_listed": round(float(want.mean()), 3),
                                    "mae": round(float(np.abs(sums[:, k] - want).mean()), 3),
                                    "right": round(float((np.rint(sums[:, k]) == want).mean()),
                                                   3)}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", required=True, type=Path)
    ap.add_argument("--data", required=True, type=Path)
    ap.add_argument("--test-frames", type=int, default=100000)
    ap.add_argument("--train-frames", type=int, default=5000)
    ap.add_argument("--probe-epochs", type=int, default=0)
    ap.add_argument("--probe-frames", type=int, default=6000)
    ap.add_argument("--probe-test-frames", type=int, default=2000)
    ap.add_argument("--kernel", type=int, default=3, choices=[1, 3])
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    model, ckpt = load_checkpoint(args.model)
    model.eval()
    if not model.cfg.object_density:
        raise SystemExit(f"{args.model}: not an object-density model (vqa train "
                         f"--object-density)")
    objects = read_objects(args.data)
    geo = GridGeometry(tuple(ckpt["frame_hw"]), model.cfg.crop_top,
                       model.cfg.pointer_hw(tuple(ckpt["grid_hw"])))
    batcher, _ = batcher_for(model, ckpt, args.data, [], progress=False)

    def cells(images: list[str]) -> torch.Tensor:
        batcher.cache.ensure(images, progress=False)
        out = []
        with torch.no_grad():
            for i in range(0, len(images), 128):
                out.append(model.attention.cells(batcher.cache.get(images[i:i + 128])[1]))
        return torch.cat(out)

    res: dict = {"model": str(args.model), "data": str(args.data)}
    for split, n in (("test", args.test_frames), ("train", args.train_frames)):
        images = frames(args.data, split, objects, n, args.seed)
        with torch.no_grad():
            sums = model.density_map(cells(images)).sum(2).numpy()
        res[split] = {"frames": len(images), "by_min_area_px": by_size(sums, images, objects)}
    if args.probe_epochs:
        t0 = time.monotonic()
        tr = frames(args.data, "train", objects, args.probe_frames, args.seed)
        te = frames(args.data, "test", objects, args.probe_test_frames, args.seed)
        xtr, xte = cells(tr), cells(te)
        ytr = torch.from_numpy(np.stack([density_target(objects[i], geo) for i in tr]))
        yte = torch.from_numpy(np.stack([density_target(objects[i], geo) for i in te]))
        h, w = geo.grid_hw
        d, k = xtr.shape[1], args.kernel
        head = torch.nn.Sequential(
            torch.nn.Conv2d(d, 64, k, padding=k // 2), torch.nn.ReLU(),
            torch.nn.Conv2d(64, 64, k, padding=k // 2), torch.nn.ReLU(),
            torch.nn.Conv2d(64, len(DENSITY_KINDS), 1))
        torch.nn.init.constant_(head[-1].bias, -4.0)
        opt = torch.optim.Adam(head.parameters(), lr=5e-4)

        def run(x: torch.Tensor) -> torch.Tensor:
            return F.softplus(torch.flatten(head(x.view(x.shape[0], d, h, w)), 2))

        curve = []
        cap = torch.tensor(3.0)
        for epoch in range(args.probe_epochs):
            perm = torch.randperm(len(tr))
            for i in range(0, len(tr), 64):
                j = perm[i:i + 64]
                p, t = run(xtr[j]), ytr[j]
                loss = ((p - t) ** 2).sum(2).mean() + F.smooth_l1_loss(p.sum(2), t.sum(2))
                opt.zero_grad()
                loss.backward()
                opt.step()
            with torch.no_grad():
                s = torch.cat([run(xte[i:i + 256]).sum(2) for i in range(0, len(te), 256)])
            want = yte.sum(2)
            mae = (s - want).abs().mean(0).tolist()
            right = (torch.minimum(s.round(), cap) == torch.minimum(want.round(), cap)
                     ).float().mean(0).tolist()
            curve.append({"epoch": epoch, "mae": dict(zip(DENSITY_KINDS, mae, strict=True)),
                          "capped_right": dict(zip(DENSITY_KINDS, right, strict=True))})
        res["probe"] = {"kernel": k, "train_frames": len(tr), "test_frames": len(te),
                        "epochs": curve, "wall_s": round(time.monotonic() - t0, 1)}
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
