"""Whether finer frozen features count a frame's cars and pedestrians better: the same
density probe (two 3x3 convolutions, `--density-kernel 3`'s head) trained on the frozen
EfficientNet-Lite0's last stride-8 block and on its last stride-16 block (the one the
`+s16` encoder packs), at the scene model's input (256x448, the top 20% cut).

    python benchmarks/density_resolution.py --data runs/scene-ds9o \
        [--train-frames 6000 --test-frames 2000 --epochs 6 --lr 5e-4 --cache F.pt]

Prints JSON per stride: the grid, the test frames' mean absolute count error per kind
after each epoch and the share right with the count questions' "3 or more" cap. Each
block's features are standardised per channel first: raw, the probe's heads stayed at
zero counts. On runs/scene-ds9o (5,000 training frames, 8 epochs at lr 5e-4) both strides
were still improving at the end, so a run tells which learns faster, not which can count. The
features are computed here (not the dataset's cache, which holds no stride-8 grid), so the
frames are a seeded sample of the dataset's objects.json; `--cache` keeps them in a file
for the next run with the same frames (9 min for 6,500 frames on one core).
"""

from __future__ import annotations

import argparse
import csv
import json
import time
from pathlib import Path

import numpy as np
import torch
from density_probe import fit_probe  # benchmarks/, the script's own folder

from whydrive.vqa.density import DensityHead, density_target, read_objects
from whydrive.vqa.encoders import EfficientNetLiteEncoder, load_rgb
from whydrive.vqa.grounding import GridGeometry

INPUT_HW, CROP_TOP = (256, 448), 0.2


def sample(data: Path, split: str, objects: dict, n: int, seed: int) -> list[str]:
    with (data / f"{split}.csv").open() as f:
        have = sorted({r["Path"] for r in csv.DictReader(f)} & set(objects))
    return [str(x) for x in np.random.default_rng(seed).permutation(have)[:n]]


def features(enc: EfficientNetLiteEncoder, data: Path, images: list[str], blocks: dict
             ) -> dict[int, torch.Tensor]:
    """Each stride's last block output (float16), for every image."""
    out: dict[int, list[torch.Tensor]] = {s: [] for s in blocks}
    n = enc.net
    with torch.no_grad():
        for i in range(0, len(images), 16):
            x = enc.preprocess([load_rgb(data / im) for im in images[i:i + 16]])
            x = n._swish(n._bn0(n._conv_stem(x)))
            for j, block in enumerate(n._blocks):
                x = block(x)
                for s, b in blocks.items():
                    if j == b:
                        out[s].append(x.half())
                if j >= max(blocks.values()):
                    break
    return {s: torch.cat(v) for s, v in out.items()}


def lite0_blocks() -> tuple[EfficientNetLiteEncoder, dict[int, int]]:
    """The frozen EfficientNet-Lite0 at the scene model's input, and the index of its last
    block at stride 8 and at stride 16."""
    enc = EfficientNetLiteEncoder("lite0", INPUT_HW)
    enc.crop_top = CROP_TOP
    strides = [np.ravel(b._block_args.stride)[0] for b in enc.net._blocks]
    total = 2 * np.cumprod(strides)
    return enc, {s: int(np.nonzero(total == s)[0][-1]) for s in (8, 16)}


def sampled_features(args, objects: dict, enc: EfficientNetLiteEncoder, blocks: dict
                     ) -> tuple[list[str], list[str], dict, dict]:
    """The seeded training and test frames (`--train-frames`, `--test-frames`, `--seed`)
    and their `blocks`' features, read from `--cache` where it holds these very frames,
    else computed (and kept there when `--cache` is given)."""
    tr = sample(args.data, "train", objects, args.train_frames, args.seed)
    te = sample(args.data, "test", objects, args.test_frames, args.seed)
    if args.cache is not None and args.cache.exists():
        cached = torch.load(args.cache, weights_only=True)
        if list(cached["train"]) != tr or list(cached["test"]) != te or \
                set(cached["ftr"]) != set(blocks):
            raise SystemExit(f"{args.cache}: features of other frames or blocks; expected "
                             f"the same --data, --train-frames, --test-frames and --seed")
        return tr, te, cached["ftr"], cached["fte"]
    ftr, fte = features(enc, args.data, tr, blocks), features(enc, args.data, te, blocks)
    if args.cache is not None:
        torch.save({"train": tr, "test": te, "ftr": ftr, "fte": fte}, args.cache)
    return tr, te, ftr, fte


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, type=Path)
    ap.add_argument("--train-frames", type=int, default=6000)
    ap.add_argument("--test-frames", type=int, default=2000)
    ap.add_argument("--epochs", type=int, default=6)
    ap.add_argument("--lr", type=float, default=5e-4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cache", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    objects = read_objects(args.data)
    enc, blocks = lite0_blocks()
    t0 = time.monotonic()
    tr, te, ftr, fte = sampled_features(args, objects, enc, blocks)
    frame_hw = load_rgb(args.data / tr[0]).shape[:2]
    res: dict = {"data": str(args.data), "train_frames": len(tr), "test_frames": len(te),
                 "epochs": args.epochs, "lr": args.lr,
                 "features_s": round(time.monotonic() - t0, 1), "strides": {}}
    for s in (8, 16):
        torch.manual_seed(args.seed)
        # Standardised per channel (on the training frames): the raw blocks' scales differ
        # by channel, and unscaled inputs killed the probe's ReLUs at lr 1e-3.
        mu = ftr[s].float().mean((0, 2, 3), keepdim=True)
        sd = ftr[s].float().std((0, 2, 3), keepdim=True).clamp_min(1e-3)
        xtr, xte = ((ftr[s] - mu) / sd).half(), ((fte[s] - mu) / sd).half()
        c, h, w = xtr.shape[1:]
        geo = GridGeometry(tuple(frame_hw), CROP_TOP, (h, w))
        ytr = torch.from_numpy(np.stack([density_target(objects[i], geo) for i in tr]))
        yte = torch.from_numpy(np.stack([density_target(objects[i], geo) for i in te]))
        head = DensityHead(c, 3, (h, w))
        t1 = time.monotonic()
        curve = fit_probe(head, xtr.flatten(2), ytr, xte.flatten(2), yte, args.epochs, args.lr,
                          lambda row, s=s: print(json.dumps({"stride": s, **row}), flush=True))
        res["strides"][str(s)] = {"grid": [h, w], "channels": c, "epochs": curve,
                                  "train_s": round(time.monotonic() - t1, 1)}
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
