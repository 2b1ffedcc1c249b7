"""Prints JSON: a maneuver model on a dataset's frames, on their mirror images (answers left
and right swapped back), and on the average of the two (test-time mirroring). Issue 18's
probe of whether the transfer errors are mirror-symmetric.

    python benchmarks/mirror_tta.py --model runs/x18w/m-aug --data runs/vqa-ad-neutral \
        --split all --out runs/vqa-ad-neutral-mirrored
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

from PIL import Image

from whydrive.vqa.data import read_split
from whydrive.vqa.evaluate import predict, score
from whydrive.vqa.train import load_checkpoint

SWAP = {"left": "right", "right": "left"}


def mirrored_answer(answer: str) -> str:
    return " ".join(SWAP.get(w, w) for w in answer.split())


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", type=Path, required=True)
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--split", default="test")
    ap.add_argument("--out", type=Path, required=True,
                    help="where the dataset's mirrored copy goes (made once)")
    args = ap.parse_args()
    if not args.out.exists():
        shutil.copytree(args.data, args.out, ignore=shutil.ignore_patterns("features"))
        for p in (args.out / "images").rglob("*.jpg"):
            Image.open(p).transpose(Image.Transpose.FLIP_LEFT_RIGHT).save(p, quality=95)
    model, ckpt = load_checkpoint(args.model)
    answers = ckpt["answers"]
    items = read_split(args.data, args.split)
    plain = predict(model, ckpt, args.data, items, progress=False)
    flipped = predict(model, ckpt, args.out, read_split(args.out, args.split), progress=False)
    cols = [answers.index(mirrored_answer(a)) if mirrored_answer(a) in answers else i
            for i, a in enumerate(answers)]
    back = flipped[:, cols]
    out = {"model": str(args.model), "data": str(args.data), "split": args.split}
    for name, probs in (("plain", plain), ("mirrored", back), ("averaged", (plain + back) / 2)):
        r = score(items, probs, answers)
        out[name] = {"accuracy": round(r["accuracy"], 4),
                     "per_category": {k: round(v, 3) for k, v in r["per_category"].items()
                                      if v is not None}}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
