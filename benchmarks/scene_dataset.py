"""Prints JSON: building a scene-protocol dataset from recorded busy drives, timed.

    whydrive drive --driver expert --town town01 --traffic busy --routes 25 --seed 11 \\
        --fps 10 --no-video --out runs/scene-drive-town01
    whydrive drive --driver expert --town town02 --traffic busy --routes 20 --seed 7 \\
        --fps 10 --no-video --out runs/causes-town02-expert
    python benchmarks/scene_dataset.py --drives runs/scene-drive-town01 \\
        runs/causes-town02-expert --size 24000 --out runs/scene-ds [--twice]

With --twice it builds again into OUT-again and says whether every file is byte-identical.
"""

import argparse
import filecmp
import json
import shutil
import time
from pathlib import Path

from whydrive.dataset.build import BuildConfig, build_dataset


def _same(a: Path, b: Path) -> bool:
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    return all(filecmp.cmp(a / f, b / f, shallow=False) for f in files) and files == sorted(
        p.relative_to(b) for p in b.rglob("*") if p.is_file())


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--drives", type=Path, nargs="+", required=True)
    ap.add_argument("--size", default="24000")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("runs/scene-ds"))
    ap.add_argument("--twice", action="store_true")
    args = ap.parse_args()
    cfg = BuildConfig(protocol="scene", size=args.size, seed=args.seed)
    shutil.rmtree(args.out, ignore_errors=True)
    t0 = time.perf_counter()
    card = build_dataset(args.drives, args.out, cfg)
    wall = time.perf_counter() - t0
    fam = {split: {f: {k: st.get(k) for k in ("questions", "answers", "majority_share",
                                               "uniform_share", "entropy_bits")}
                   for f, st in fams.items()} for split, fams in card["families"].items()}
    import csv

    frames, questions = set(), 0
    for split in ("train", "test"):
        with (args.out / f"{split}.csv").open() as f:
            for r in csv.DictReader(f):
                frames.add(r["Path"])
                questions += 1
    out = {"frames": len(frames), "questions": questions,
           "questions_with_paraphrase_split": card["questions"], "answers": card["answers"],
           "wall_s": round(wall, 1), "families": fam}
    if args.twice:
        # Same directory name (the card's title), another parent.
        again = args.out.with_name(args.out.name + "-again") / args.out.name
        shutil.rmtree(again.parent, ignore_errors=True)
        build_dataset(args.drives, again, cfg)
        out["byte_identical"] = _same(args.out, again)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
