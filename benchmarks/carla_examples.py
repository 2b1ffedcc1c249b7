"""Writes the transfer report's examples: CARLA frames (an imported VQA-AD dataset) with a
model's answer to the neutral question and where it looked, right and wrong (issue 18).

For each frame the model answers "What is the car doing?" (the dataset's first question of
the frame); the evidence map is its question-guided attention (the first glimpse's weights
over the image grid, `StrongVQA.outputs`), drawn over the part of the frame the encoder
sees (below `crop_top`). Prints JSON (accuracy on the frames drawn from, the files written).

    python benchmarks/carla_examples.py --model runs/x18w/m --data runs/vqa-ad-neutral \
        --out docs/transfer
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from PIL import Image, ImageDraw

from whydrive.vqa.data import read_split
from whydrive.vqa.encoders import load_rgb
from whydrive.vqa.explainer import Explainer


def _short(answer: str) -> str:
    """The maneuver an answer names, in two or three words."""
    a = answer.lower().split(" because")[0]  # the reason names the other side too
    side = "left" if " left" in a else "right" if " right" in a else ""
    if not side:
        return "straight" if "straight" in a else answer[:40]
    return f"{side} at junction" if "junction" in a else side


def overlay(frame: np.ndarray, attention: np.ndarray, grid_hw: tuple[int, int],
            crop_top: float) -> np.ndarray:
    """The frame with the attention (P,) drawn as a red heat map over the encoder's view
    (`grid_hw`: the attention's cells, `ModelConfig.pointer_hw`)."""
    h, w = frame.shape[:2]
    top = int(round(h * crop_top))
    heat = attention.reshape(grid_hw)
    heat = heat / max(float(heat.max()), 1e-9)
    im = Image.fromarray((heat * 255).astype(np.uint8)).resize((w, h - top),
                                                                Image.Resampling.BILINEAR)
    a = np.asarray(im).astype(np.float32)[..., None] / 255.0
    out = frame.astype(np.float32).copy()
    red = np.array([255.0, 40.0, 20.0])
    out[top:] = out[top:] * (1 - 0.6 * a) + red * 0.6 * a
    out[:top] *= 0.6  # what the encoder never sees
    return out.clip(0, 255).astype(np.uint8)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", type=Path, required=True)
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--split", default="all")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--per-kind", type=int, default=6, help="frames right and wrong each")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    ex = Explainer(args.model, runtime="torch")
    items = read_split(args.data, args.split)
    first: dict[str, object] = {}
    for it in items:
        first.setdefault(it.image, it)
    frames = list(first.values())
    cfg = ex.config
    right, wrong = [], []
    for it in frames:
        img = load_rgb(args.data / it.image)
        prev = load_rgb(args.data / it.prev_image)
        pooled, grid = ex._encode([img, prev])
        batch = ex.inputs(pooled[:1], grid[:1], grid[1:] if cfg.reads_prev_frame else None,
                          [it.question])
        with torch.no_grad():
            out = ex.model.outputs(batch)
        p = torch.softmax(out["logits"] / ex.temperature, dim=1)[0].numpy()
        k = int(p.argmax())
        rec = (it, ex.answers[k], float(p[k]), out["attention"][0, 0].numpy())
        (right if ex.answers[k] == it.answer else wrong).append(rec)
    rng = np.random.default_rng(args.seed)
    args.out.mkdir(parents=True, exist_ok=True)
    written = {}
    for name, recs in (("right", right), ("wrong", wrong)):
        pick = [recs[i] for i in sorted(rng.choice(len(recs), min(args.per_kind, len(recs)),
                                                   replace=False))] if recs else []
        tiles = []
        for it, ans, p, att in pick:
            img = load_rgb(args.data / it.image)
            tile = Image.fromarray(overlay(img, att, cfg.pointer_hw(tuple(ex.ckpt["grid_hw"])),
                                            cfg.crop_top))
            tile = tile.resize((320, 240), Image.Resampling.BILINEAR)
            d = ImageDraw.Draw(tile)
            d.rectangle([0, 0, 320, 34], fill=(0, 0, 0))
            d.text((4, 2), f"said: {_short(ans)} ({p:.2f})", fill=(255, 255, 255))
            d.text((4, 18), f"true: {_short(it.answer)}", fill=(120, 255, 120)
                   if name == "right" else (255, 140, 140))
            tiles.append(np.asarray(tile))
        if not tiles:
            continue
        cols = 3
        rows = [np.concatenate(tiles[i:i + cols] + [np.zeros_like(tiles[0])] * (
            cols - len(tiles[i:i + cols])), axis=1) for i in range(0, len(tiles), cols)]
        path = args.out / f"carla_{name}.png"
        Image.fromarray(np.concatenate(rows, axis=0)).save(path)
        written[name] = str(path)
    n = len(right) + len(wrong)
    print(json.dumps({"model": str(args.model), "data": str(args.data), "frames": n,
                      "accuracy_first_question": round(len(right) / n, 4) if n else None,
                      "files": written}))


if __name__ == "__main__":
    main()
