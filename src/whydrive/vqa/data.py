"""Reading dataset splits for VQA, and the image-feature cache.

Image features are computed once per dataset and encoder, and cached under
`DIR/features/<encoder>-<H>x<W>/` (index.json naming chunk files of tensors and keys),
with the mirrored frames' features beside them (key prefix `mirror:`) for the strong
model's augmentation.
"""

from __future__ import annotations

import csv
import json
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from whydrive.dataset.layout import DATASET_FORMAT, tokenize
from whydrive.vqa.encoders import ImageEncoder, load_rgb


@dataclass(frozen=True)
class Item:
    question_id: int
    question: str
    answer: str
    qtype: str
    image: str
    prev_image: str
    category: str
    town: str
    segment: str
    premise_true: bool


def read_split(root: str | Path, split: str) -> list[Item]:
    root = Path(root)
    path = root / f"{split}.csv"
    if not path.exists():
        have = sorted(p.stem for p in root.glob("*.csv"))
        raise ValueError(f"{root}: no split {split!r} (have {', '.join(have) or 'none'})")
    info = root / "meta" / "info.json"
    if info.exists() and json.loads(info.read_text()).get("format") != DATASET_FORMAT:
        raise ValueError(f"{info}: not a whydrive dataset")
    items = []
    with path.open(newline="") as f:
        for r in csv.DictReader(f):
            items.append(Item(int(r["Question_ID"]), r["Question"], r["Answer"], r["Type"],
                              r["Path"], r.get("PrevPath") or r["Path"], r["Category"],
                              r["Town"], r["Segment"], r.get("PremiseTrue", "1") != "0"))
    return items


_LR = re.compile(r"\b(left|right)\b", re.IGNORECASE)


def mirror_text(text: str) -> str:
    """Swap the words left and right (keeping case), for mirrored frames."""
    def swap(m: re.Match) -> str:
        w = m.group(0)
        out = "right" if w.lower() == "left" else "left"
        return out.capitalize() if w[0].isupper() else out
    return _LR.sub(swap, text)


class Vocabulary:
    """Question tokens; 0 is padding, 1 unknown."""

    PAD, UNK = 0, 1

    def __init__(self, tokens: list[str]) -> None:
        self.tokens = ["<pad>", "<unk>", *sorted(set(tokens))]
        self.index = {t: i for i, t in enumerate(self.tokens)}

    @classmethod
    def from_questions(cls, questions: list[str]) -> Vocabulary:
        toks: set[str] = set()
        for q in questions:
            toks.update(tokenize(q))
            toks.update(tokenize(mirror_text(q)))
        return cls(sorted(toks))

    def encode(self, question: str) -> list[int]:
        return [self.index.get(t, self.UNK) for t in tokenize(question)] or [self.UNK]

    def unknown_words(self, question: str) -> list[str]:
        return [t for t in tokenize(question) if t not in self.index]

    def batch(self, questions: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        ids = [self.encode(q) for q in questions]
        n = max(len(x) for x in ids)
        out = torch.zeros(len(ids), n, dtype=torch.long)
        for i, x in enumerate(ids):
            out[i, :len(x)] = torch.tensor(x)
        return out, torch.tensor([len(x) for x in ids])


class FeatureCache:
    """Pooled vectors and grids of a dataset's images under one encoder."""

    def __init__(self, root: str | Path, encoder: ImageEncoder) -> None:
        self.root = Path(root)
        self.encoder = encoder
        self.dir = self.root / "features" / encoder.cache_name
        self.keys: list[str] = []
        self.pooled = torch.zeros(0, encoder.channels)
        self.grid: torch.Tensor | None = None
        self.chunks: list[str] = []
        index = self.dir / "index.json"
        if index.exists():
            # index.json names the chunk files in order; each chunk is written before the
            # index that names it, so an interrupted run loses at most the chunk in hand.
            chunks = json.loads(index.read_text())
            if chunks and not str(chunks[0]).endswith(".pt"):  # the first, one-file layout
                data = torch.load(self.dir / "features.pt", weights_only=True)
                self._add(chunks, [data["pooled"]], [data["grid"]])
                (self.dir / "features.pt").unlink()
                chunks = list(self.chunks)
                self.keys, self.chunks = [], []
            ps, gs = [], []
            for name in chunks:
                data = torch.load(self.dir / name, weights_only=True)
                ps.append(data["pooled"])
                gs.append(data["grid"])
                self.keys += data["keys"]
            self.pooled, self.grid = torch.cat(ps), torch.cat(gs)
            self.chunks = chunks
        self.pos = {k: i for i, k in enumerate(self.keys)}

    def ensure(self, keys: list[str], batch: int = 16, progress: bool = True,
               save_every_s: float = 60.0) -> None:
        """Compute the features of `keys` ('images/..' or 'mirror:images/..') not cached.
        What is computed is saved every `save_every_s`, so an interrupted run resumes."""
        import time

        todo = sorted({k for k in keys if k not in self.pos})
        if not todo:
            return
        done: list[str] = []
        pooled, grids = [], []
        last = time.monotonic()
        for i in tqdm(range(0, len(todo), batch), desc=f"features ({self.encoder.name})",
                      disable=not progress, unit="batch"):
            frames = []
            for k in todo[i:i + batch]:
                img = load_rgb(self.root / k.removeprefix("mirror:"))
                frames.append(np.ascontiguousarray(img[:, ::-1]) if k.startswith("mirror:")
                              else img)
            p, g = self.encoder.encode(frames)
            pooled.append(p.float())
            grids.append(g.half())
            done += todo[i:i + batch]
            if time.monotonic() - last > save_every_s:
                self._add(done, pooled, grids)
                done, pooled, grids = [], [], []
                last = time.monotonic()
        if done:
            self._add(done, pooled, grids)

    def _add(self, keys: list[str], pooled: list[torch.Tensor], grids: list[torch.Tensor]
             ) -> None:
        new_p, new_g = torch.cat(pooled), torch.cat(grids)
        self.pooled = torch.cat([self.pooled, new_p]) if len(self.keys) else new_p
        self.grid = torch.cat([self.grid, new_g]) if self.grid is not None else new_g
        self.keys = self.keys + keys
        self.pos = {k: i for i, k in enumerate(self.keys)}
        self.dir.mkdir(parents=True, exist_ok=True)
        name = f"features-{len(self.chunks):04d}.pt"
        tmp = self.dir / (name + ".tmp")
        torch.save({"pooled": new_p, "grid": new_g, "keys": keys}, tmp)
        os.replace(tmp, self.dir / name)
        self.chunks.append(name)
        tmp = self.dir / "index.json.tmp"
        tmp.write_text(json.dumps(self.chunks))
        os.replace(tmp, self.dir / "index.json")

    def get(self, keys: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        idx = torch.tensor([self.pos[k] for k in keys])
        return self.pooled[idx], self.grid[idx].float()
