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
    family: str = ""
    """The scene protocol's question family (empty for the maneuver protocols)."""
    cause: str = ""
    actor_id: int = -1
    box: tuple[float, float, float, float] | None = None
    """The box (x0, y0, x1, y1; frame pixels) of the object the answer is about."""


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
                              r["Town"], r["Segment"], r.get("PremiseTrue", "1") != "0",
                              r.get("Family") or "", r.get("Cause") or "",
                              _int(r.get("Actor_ID"), path, "Actor_ID"),
                              _box(r.get("Box"), path)))
    return items


def _int(text: str | None, path: Path, field: str) -> int:
    if not text:
        return -1
    try:
        return int(text)
    except ValueError:
        raise ValueError(f"{path}: field {field} is {text!r}, expected an integer or "
                         f"nothing") from None


def _box(text: str | None, path: Path) -> tuple[float, float, float, float] | None:
    if not text:
        return None
    try:
        x0, y0, x1, y1 = (float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"{path}: field Box is {text!r}, expected x0,y0,x1,y1 in "
                         f"pixels or nothing") from None
    return (x0, y0, x1, y1)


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
    def from_tokens(cls, tokens: list[str]) -> Vocabulary:
        """The vocabulary a checkpoint saved (`tokens` in their order, padding and unknown
        first), so that every token keeps its index."""
        v = cls([])
        v.tokens = list(tokens)
        v.index = {t: i for i, t in enumerate(v.tokens)}
        return v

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
    """Pooled vectors and grids of a dataset's images under one encoder.

    Chunk files are memory-mapped, not read: a scene dataset's grids take ~10 GB, and
    mapped pages are shared by every process reading the same cache (a model and its
    baselines training side by side) and left to the OS to keep or drop."""

    def __init__(self, root: str | Path, encoder: ImageEncoder) -> None:
        self.root = Path(root)
        self.encoder = encoder
        self.dir = self.root / "features" / encoder.cache_name
        self.keys: list[str] = []
        self.chunks: list[str] = []
        self._parts: list[tuple[torch.Tensor, torch.Tensor]] = []
        self.pos: dict[str, tuple[int, int]] = {}
        index = self.dir / "index.json"
        if index.exists():
            # index.json names the chunk files in order; each chunk is written before the
            # index that names it, so an interrupted run loses at most the chunk in hand.
            chunks = json.loads(index.read_text())
            if chunks and not str(chunks[0]).endswith(".pt"):  # the first, one-file layout
                data = torch.load(self.dir / "features.pt", weights_only=True)
                self._add(chunks, [data["pooled"]], [data["grid"]])
                (self.dir / "features.pt").unlink()
            else:
                for name in chunks:
                    d = torch.load(self.dir / name, weights_only=True, mmap=True)
                    self._append(d["keys"], d["pooled"], d["grid"])
                    self.chunks.append(name)

    def _append(self, keys: list[str], pooled: torch.Tensor, grid: torch.Tensor) -> None:
        c = len(self._parts)
        self._parts.append((pooled, grid))
        for r, k in enumerate(keys):
            self.pos[k] = (c, r)
        self.keys += keys

    @property
    def grid_hw(self) -> tuple[int, int]:
        return tuple(self._parts[0][1].shape[2:])

    def ensure(self, keys: list[str], batch: int = 16, progress: bool = True,
               save_every_s: float = 60.0) -> None:
        """Compute the features of `keys` (as `load` reads them) not cached.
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
            frames = [self.load(k) for k in todo[i:i + batch]]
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

    def load(self, key: str) -> np.ndarray:
        """The frame a key names: 'images/..', 'mirror:images/..' (flipped left to right),
        or an augmented one (`whydrive.vqa.augment.augment_key`)."""
        from whydrive.vqa.augment import Draw, parse_key

        aug = parse_key(key)
        if aug is not None:
            return Draw.of(aug.variant, aug.frame, aug.crop, aug.style).apply(
                self.load(aug.image))
        img = load_rgb(self.root / key.removeprefix("mirror:"))
        return np.ascontiguousarray(img[:, ::-1]) if key.startswith("mirror:") else img

    def _add(self, keys: list[str], pooled: list[torch.Tensor], grids: list[torch.Tensor]
             ) -> None:
        import fcntl

        new_p, new_g = torch.cat(pooled), torch.cat(grids)
        self.dir.mkdir(parents=True, exist_ok=True)
        index = self.dir / "index.json"
        # Several processes may fill one cache (a test and a paraphrase evaluation side by
        # side): under the lock each takes the next free chunk name and adds it to the
        # index on disk, so neither overwrites the other's chunk or drops it from the index.
        with open(self.dir / "index.lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            on_disk = json.loads(index.read_text()) if index.exists() else []
            if on_disk and not str(on_disk[0]).endswith(".pt"):
                on_disk = []  # the first, one-file layout's index (keys), being converted
            chunks = list(dict.fromkeys([*on_disk, *self.chunks]))
            n = len(chunks)
            while (self.dir / f"features-{n:04d}.pt").exists():
                n += 1
            name = f"features-{n:04d}.pt"
            tmp = self.dir / f"{name}.{os.getpid()}.tmp"
            torch.save({"pooled": new_p, "grid": new_g, "keys": keys}, tmp)
            os.replace(tmp, self.dir / name)
            chunks.append(name)
            tmp = self.dir / f"index.json.{os.getpid()}.tmp"
            tmp.write_text(json.dumps(chunks))
            os.replace(tmp, index)
        del new_p, new_g
        # Read back mapped, as a later run would: kept in hand, a scene dataset's freshly
        # computed grids stayed in anonymous memory (14 GB; two trainings side by side ran
        # out of memory), where mapped pages are the OS's to drop and share.
        d = torch.load(self.dir / name, weights_only=True, mmap=True)
        self._append(d["keys"], d["pooled"], d["grid"])
        self.chunks = chunks

    def get(self, keys: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        where = [self.pos[k] for k in keys]
        p0, g0 = self._parts[0]
        pooled = torch.empty(len(keys), *p0.shape[1:], dtype=torch.float32)
        grid = torch.empty(len(keys), *g0.shape[1:], dtype=torch.float32)
        by_chunk: dict[int, list[tuple[int, int]]] = {}
        for i, (c, r) in enumerate(where):
            by_chunk.setdefault(c, []).append((i, r))
        for c, pairs in by_chunk.items():
            out = torch.tensor([i for i, _ in pairs])
            rows = torch.tensor([r for _, r in pairs])
            p, g = self._parts[c]
            pooled[out] = p[rows].float()
            grid[out] = g[rows].float()
        return pooled, grid
