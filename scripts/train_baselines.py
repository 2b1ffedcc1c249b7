"""Train a scene model's question-only and image-only baselines before the model itself is done.

`whydrive vqa evaluate` (with baselines) trains both after the model, one after the other,
which costs as long again as the model's own epochs. Heads train on one thread
(`vqa.train`), so on two cores the baselines can run beside the model's epochs, on the
same feature cache. This trains them with the configs `vqa train` gives for the same flags
(`--model strong --select accuracy --epochs E --image-encoder ENC --seed S
[--object-density [--density-kernel K]]`), into
OUT/question_only and OUT/image_only; copy OUT into the model's `baselines/` and
`vqa evaluate` uses them (it checks the configs and dataset first, and trains them again if
they differ).

    python scripts/train_baselines.py --data runs/scene-ds7 --epochs 3 \
        --image-encoder efficientnet-lite0+s16 --out runs/s23/baselines
"""

from __future__ import annotations

import argparse
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="the scene dataset, as given to vqa train")
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--epochs", type=int, default=None)
    ap.add_argument("--select", default="accuracy")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--image-encoder", default=None)
    ap.add_argument("--object-density", action="store_true",
                    help="as vqa train --object-density")
    ap.add_argument("--density-kernel", type=int, default=None, choices=[1, 3])
    ap.add_argument("--which", nargs="+", default=["question_only", "image_only"],
                    choices=["question_only", "image_only"])
    args = ap.parse_args()

    import torch

    from whydrive.vqa.recipes import baseline, config_for, train_config_for
    from whydrive.vqa.scene_eval import baseline_train_config
    from whydrive.vqa.train import train_vqa

    torch.set_flush_denormal(True)  # as `whydrive vqa train` runs

    kw = {"image_encoder": args.image_encoder} if args.image_encoder else {}
    if args.object_density:
        kw["object_density"] = True
    if args.density_kernel is not None:
        kw["density_kernel"] = args.density_kernel
    mcfg = config_for("strong", args.data, **kw)
    tcfg = train_config_for("strong", args.data, split="train", seed=args.seed,
                            epochs=args.epochs, select=args.select)
    bt = baseline_train_config(tcfg)  # as `vqa evaluate` trains them
    for which in args.which:
        train_vqa(args.data, args.out / which, baseline(mcfg, which), bt, progress=True,
                  save=True)
        print(f"{which}: {args.out / which}", flush=True)


if __name__ == "__main__":
    main()
