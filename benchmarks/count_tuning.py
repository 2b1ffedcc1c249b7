"""Whether a frozen encoder is what keeps the scene explainer from counting: the density
probe of `density_resolution.py` (two 3x3 convolutions, `--density-kernel 3`'s head) on
EfficientNet-Lite0's last stride-16 block, once with the encoder frozen and once with its
stride-16 stage (the blocks after the last stride-8 one) trained with the head.

    python benchmarks/count_tuning.py --data runs/scene-ds9o \
        [--train-frames 5000 --test-frames 1500 --epochs 8 --lr 5e-4 --tune-lr 1e-4 \
         --cache F.pt]

Both arms start from the same weights and the same standardisation of the stride-16 block
(per channel, on the frozen block's training outputs), so at step 0 they are one model; the
tuned arm's blocks keep their batch-norm statistics (eval mode) and learn at `--tune-lr`.
Prints JSON per arm: after each epoch the test frames' mean absolute count error per kind,
the share right with the count questions' "3 or more" cap, and that share averaged over
the four capped counts (the count questions are sampled evenly over their answers, so this
is the figure the count family sees). The frames' stride-8 features are computed here, at
the scene model's input (256x448, the top 20% cut), for a seeded sample of the dataset's
objects.json; `--cache` keeps them for the next run with the same frames.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from density_resolution import CROP_TOP, lite0_blocks, sampled_features  # benchmarks/

from whydrive.vqa.density import (
    DENSITY_KINDS,
    DensityHead,
    count_scores,
    density_loss,
    density_target,
    read_objects,
)
from whydrive.vqa.encoders import EfficientNetLiteEncoder, load_rgb
from whydrive.vqa.grounding import GridGeometry


def balanced_right(got: np.ndarray, want: np.ndarray) -> dict[str, float]:
    """Per kind, the capped share right averaged over the capped counts 0, 1, 2, 3+."""
    out = {}
    for j, kind in enumerate(DENSITY_KINDS):
        g, w = np.minimum(np.rint(got[:, j]), 3), np.minimum(np.rint(want[:, j]), 3)
        out[kind] = float(np.mean([(g[w == c] == c).mean() for c in range(4) if (w == c).any()]))
    return out


class Stage(torch.nn.Module):
    """The encoder's blocks from the one after `first - 1` to `last`, then a fixed
    per-channel standardisation."""

    def __init__(self, enc: EfficientNetLiteEncoder, first: int, last: int) -> None:
        super().__init__()
        self.blocks = torch.nn.ModuleList(enc.net._blocks[first:last + 1])
        self.register_buffer("mu", torch.zeros(1))
        self.register_buffer("sd", torch.ones(1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for b in self.blocks:
            x = b(x)
        return (x - self.mu) / self.sd


def fit(stage: Stage, head: DensityHead, tune: bool, xtr, ytr, xte, yte, epochs: int,
        lr: float, tune_lr: float, label: str) -> list[dict]:
    for p in stage.parameters():
        p.requires_grad_(tune)
    stage.eval()  # batch-norm statistics stay ImageNet's; drop-connect off
    groups = [{"params": head.parameters(), "lr": lr}]
    if tune:
        groups.append({"params": stage.parameters(), "lr": tune_lr})
    opt = torch.optim.Adam(groups)

    def outputs(x: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return torch.cat([head(torch.flatten(stage(x[i:i + 64].float()), 2)).sum(2)
                              for i in range(0, len(x), 64)])

    fixed_tr = None if tune else torch.cat([stage(xtr[i:i + 64].float()).detach().half()
                                            for i in range(0, len(xtr), 64)])
    curve = []
    for epoch in range(epochs):
        t0 = time.monotonic()
        perm = torch.randperm(len(xtr))
        for i in range(0, len(xtr), 32):
            j = perm[i:i + 32]
            cells = stage(xtr[j].float()) if tune else fixed_tr[j].float()
            loss = density_loss(head(torch.flatten(cells, 2)), ytr[j])
            opt.zero_grad()
            loss.backward()
            opt.step()
        got, want = outputs(xte).numpy(), yte.sum(2).numpy()
        scores = count_scores(got, want)
        row = {"arm": label, "epoch": epoch, "epoch_s": round(time.monotonic() - t0, 1),
               **{m: {k: round(v[m], 3) for k, v in scores.items()}
                  for m in ("mae", "capped_right")},
               "balanced_right": {k: round(v, 3) for k, v in balanced_right(got, want).items()}}
        print(json.dumps(row), flush=True)
        curve.append(row)
    return curve


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, type=Path)
    ap.add_argument("--train-frames", type=int, default=5000)
    ap.add_argument("--test-frames", type=int, default=1500)
    ap.add_argument("--epochs", type=int, default=8)
    ap.add_argument("--lr", type=float, default=5e-4)
    ap.add_argument("--tune-lr", type=float, default=1e-4)
    ap.add_argument("--arms", nargs="+", default=["frozen", "tuned"],
                    choices=["frozen", "tuned"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--cache", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    objects = read_objects(args.data)
    enc, blocks = lite0_blocks()
    b8, b16 = blocks[8], blocks[16]
    t0 = time.monotonic()
    tr, te, ftr, fte = sampled_features(args, objects, enc, {8: b8})
    xtr, xte = ftr[8], fte[8]
    features_s = round(time.monotonic() - t0, 1)
    frame_hw = load_rgb(args.data / tr[0]).shape[:2]
    initial = {k: v.clone() for k, v in Stage(enc, b8 + 1, b16).state_dict().items()}
    res: dict = {"data": str(args.data), "train_frames": len(tr), "test_frames": len(te),
                 "epochs": args.epochs, "lr": args.lr, "tune_lr": args.tune_lr,
                 "blocks": [b8 + 1, b16], "features_s": features_s, "arms": {}}
    for arm in args.arms:
        torch.manual_seed(args.seed)
        stage = Stage(enc, b8 + 1, b16)
        stage.load_state_dict(initial)  # the tuned arm must not leak into the next
        with torch.no_grad():
            out = torch.cat([stage(xtr[i:i + 64].float()) for i in range(0, len(xtr), 64)])
        stage.mu = out.mean((0, 2, 3), keepdim=True)
        stage.sd = out.std((0, 2, 3), keepdim=True).clamp_min(1e-3)
        h, w = out.shape[2:]
        del out
        geo = GridGeometry(tuple(frame_hw), CROP_TOP, (h, w))
        ytr = torch.from_numpy(np.stack([density_target(objects[i], geo) for i in tr]))
        yte = torch.from_numpy(np.stack([density_target(objects[i], geo) for i in te]))
        head = DensityHead(stage.blocks[-1]._block_args.output_filters, 3, (h, w))
        t1 = time.monotonic()
        curve = fit(stage, head, arm == "tuned", xtr, ytr, xte, yte, args.epochs, args.lr,
                    args.tune_lr, arm)
        res["arms"][arm] = {"grid": [h, w], "epochs": curve,
                            "train_s": round(time.monotonic() - t1, 1)}
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
