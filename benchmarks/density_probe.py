"""How well an object-density model's maps count, by object size, and whether a head with
spatial context counts better from the same cells (a probe).

    python benchmarks/density_probe.py --model runs/s27/dens --data runs/scene-ds9o \
        [--probe-epochs 6 --probe-frames 6000 --kernel 3]

Prints JSON: for the test split's frames (and `--train-frames` of the training split's),
per kind, the mean listed count, the maps' mean absolute error and how often the rounded
sum is the count (`vqa.density.count_scores`); with `--probe-epochs` also a fresh head
(`vqa.density.DensityHead`, the one `--density-kernel K` builds) trained on the model's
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

from whydrive.vqa.checkpoint import load_checkpoint
from whydrive.vqa.density import (
    DensityHead,
    count_scores,
    density_loss,
    density_target,
    listed_counts,
    read_objects,
)
from whydrive.vqa.evaluate import batcher_for
from whydrive.vqa.grounding import GridGeometry


def frames(data: Path, split: str, objects: dict, n: int, seed: int) -> list[str]:
    with (data / f"{split}.csv").open() as f:
        have = sorted({r["Path"] for r in csv.DictReader(f)} & set(objects))
    return list(np.random.default_rng(seed).permutation(have)[:n])


def fit_probe(head: torch.nn.Module, xtr: torch.Tensor, ytr: torch.Tensor,
              xte: torch.Tensor, yte: torch.Tensor, epochs: int, lr: float,
              on_epoch=None) -> list[dict]:
    """Train a density head (`vqa.density.DensityHead`) on fixed features (N, D, P) and
    their targets with `vqa.density.density_loss`, scoring the test frames' counts after
    each epoch (`count_scores`: mean absolute error, right with the "3 or more" cap)."""
    opt = torch.optim.Adam(head.parameters(), lr=lr)
    curve = []
    for epoch in range(epochs):
        perm = torch.randperm(len(xtr))
        for i in range(0, len(xtr), 64):
            j = perm[i:i + 64]
            loss = density_loss(head(xtr[j].float()), ytr[j])
            opt.zero_grad()
            loss.backward()
            opt.step()
        with torch.no_grad():
            got = torch.cat([head(xte[i:i + 256].float()).sum(2)
                             for i in range(0, len(xte), 256)])
        scores = count_scores(got.numpy(), yte.sum(2).numpy())
        curve.append({"epoch": epoch,
                      **{m: {k: round(v[m], 3) for k, v in scores.items()}
                         for m in ("mae", "capped_right")}})
        if on_epoch is not None:
            on_epoch(curve[-1])
    return curve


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
        res[split] = {"frames": len(images), **count_scores(sums, listed_counts(objects, images))}
    if args.probe_epochs:
        t0 = time.monotonic()
        tr = frames(args.data, "train", objects, args.probe_frames, args.seed)
        te = frames(args.data, "test", objects, args.probe_test_frames, args.seed)
        xtr, xte = cells(tr), cells(te)
        ytr = torch.from_numpy(np.stack([density_target(objects[i], geo) for i in tr]))
        yte = torch.from_numpy(np.stack([density_target(objects[i], geo) for i in te]))
        head = DensityHead(xtr.shape[1], args.kernel, geo.grid_hw)
        curve = fit_probe(head, xtr, ytr, xte, yte, args.probe_epochs, 5e-4)
        res["probe"] = {"kernel": args.kernel, "train_frames": len(tr), "test_frames": len(te),
                        "epochs": curve, "wall_s": round(time.monotonic() - t0, 1)}
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
