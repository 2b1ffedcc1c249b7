"""Prints JSON: a maneuver model on a dataset's frames, on their mirror images (the feature
cache's `mirror:` frames, questions and answers with left and right swapped back), and on
the average of the two (test-time mirroring). Issue 18's probe of whether the transfer
errors are mirror-symmetric.

    python benchmarks/mirror_tta.py --model runs/x18w/m-aug --data runs/vqa-ad-neutral \
        --split all
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

from whydrive.vqa.checkpoint import load_checkpoint
from whydrive.vqa.data import mirror_text, read_split
from whydrive.vqa.evaluate import predict, score


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", type=Path, required=True)
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--split", default="test")
    args = ap.parse_args()
    model, ckpt = load_checkpoint(args.model)
    answers = ckpt["answers"]
    items = read_split(args.data, args.split)
    mirrored = [dataclasses.replace(i, image="mirror:" + i.image,
                                    prev_image="mirror:" + i.prev_image,
                                    question=mirror_text(i.question)) for i in items]
    plain = predict(model, ckpt, args.data, items, progress=False)
    flipped = predict(model, ckpt, args.data, mirrored, progress=False)
    cols = [answers.index(mirror_text(a)) if mirror_text(a) in answers else i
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
