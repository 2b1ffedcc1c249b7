"""The Explainer: a camera frame and a question in, the top answers with calibrated
probabilities out. The dashboard, `vqa ask` and the faithfulness checks all go through it.
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import xxhash

from whydrive.dataset.build import PREV_OFFSET_S
from whydrive.vqa.answer_types import AnswerTypes
from whydrive.vqa.checkpoint import CHECKPOINT_FILE, load_checkpoint
from whydrive.vqa.data import Vocabulary
from whydrive.vqa.grounding import Evidence, GridGeometry, decode
from whydrive.vqa.models import ModelConfig
from whydrive.vqa.onnx_encoder import (
    make_runtime_head,
    make_runtime_image_encoder,
    make_runtime_sentences,
)
from whydrive.vqa.refusal import REFUSAL, RefusalModel


def _frame_key(frame: np.ndarray) -> bytes:
    """The feature cache's key of a frame: its shape, dtype and pixels. A non-cryptographic
    128-bit hash: the cache is the process's own (nobody else picks its frames), and
    blake2b of a 640x480 frame took 1 ms of the 20 ms budget against xxh3's 0.05."""
    return (repr((frame.shape, frame.dtype.str)).encode()
            + xxhash.xxh3_128(np.ascontiguousarray(frame).data).digest())


@dataclass(frozen=True)
class Answer:
    answer: str
    p: float


class Explainer:
    def __init__(self, model_dir: str | Path, runtime: str | None = None) -> None:
        """`runtime`: onnx or torch for the image encoder, MiniLM and the strong model's
        heads (default: $WHYDRIVE_RUNTIME, else onnx; torch where ONNX Runtime is missing)."""
        self.model_dir = Path(model_dir)
        self.model, ckpt = load_checkpoint(self.model_dir)
        self.ckpt = ckpt
        self.config: ModelConfig = self.model.cfg
        self.answers: list[str] = list(ckpt["answers"])
        self.temperature = float(ckpt["temperature"])
        # The previous frame is to be as much earlier as in the training data.
        offset = ckpt.get("prev_offset_s")
        self.prev_offset_s = PREV_OFFSET_S if offset is None else float(offset)
        self.vocab = Vocabulary.from_tokens(ckpt["vocab"])
        cfg = self.config
        self.encoder = make_runtime_image_encoder(cfg.image_encoder, tuple(cfg.input_hw),
                                                  cfg.vgg_weights, cfg.crop_top, runtime)
        self.sentences = make_runtime_sentences(runtime) if cfg.kind == "strong" else None
        # `model` stays the torch module; answers go through `head` (the same maths). A
        # grounding model answers and points in one torch pass (`outputs`).
        self.grounding = bool(cfg.grounding)
        self.head = self.model if self.grounding else make_runtime_head(
            self.model, (int(ckpt["image_channels"]), *map(int, ckpt["grid_hw"])), runtime)
        self.refusal = RefusalModel.from_dict(ckpt["refusal"]) if ckpt.get("refusal") \
            else None
        # Which answers each family of question takes (`vqa.answer_types`); checkpoints
        # before it score every answer for every question.
        self.answer_types = AnswerTypes.from_dict(ckpt["answer_types"]) \
            if ckpt.get("answer_types") and cfg.use_question and self.sentences is not None \
            else None
        # The questions it was trained on: "scene" (families of questions about traffic)
        # or a maneuver protocol. Checkpoints before the field: a scene one refuses.
        self.protocol = ckpt.get("protocol") or ("scene" if REFUSAL in self.answers
                                                 else "maneuver")
        # The world it learnt from: with far-side light heads (drives recorded with
        # `--far-signals`), which a live drive should then draw too.
        self.far_signals = bool((ckpt.get("world") or {}).get("far_signals", False))
        self.geometry = GridGeometry(tuple(ckpt["frame_hw"]), cfg.crop_top,
                                     cfg.pointer_hw(tuple(ckpt["grid_hw"]))) \
            if self.grounding else None
        file = self.model_dir / CHECKPOINT_FILE if self.model_dir.is_dir() else self.model_dir
        self.checkpoint_hash = hashlib.sha256(file.read_bytes()).hexdigest()
        # A live stream asks about frame t with an earlier one as the previous frame:
        # keeping the last few frames' features means each frame goes through the CNN once.
        self._features: OrderedDict[bytes, tuple[torch.Tensor, torch.Tensor]] = OrderedDict()
        self.feature_cache_size = 16

    def _encode(self, frames: list[np.ndarray]) -> tuple[torch.Tensor, torch.Tensor]:
        keys = [_frame_key(f) for f in frames]
        # The first index of each distinct frame not yet cached.
        todo = list({k: i for i, k in reversed(list(enumerate(keys)))
                     if k not in self._features}.values())
        if todo:
            pooled, grid = self.encoder.encode([frames[i] for i in todo])
            for n, i in enumerate(todo):
                self._features[keys[i]] = (pooled[n], grid[n])
        for k in keys:
            self._features.move_to_end(k)
        while len(self._features) > max(self.feature_cache_size, len(keys)):
            self._features.popitem(last=False)
        got = [self._features[k] for k in keys]
        # numpy's copy, not torch's: a torch op this size runs on its OpenMP threads, whose
        # spinning afterwards took ~8 ms of CPU per answer from ONNX Runtime on 2 cores.
        return tuple(torch.from_numpy(np.stack([g[i].numpy() for g in got])) for i in (0, 1))

    def unknown_words(self, question: str) -> list[str]:
        """Words the paper model has never seen (the strong model's encoder knows them)."""
        return self.vocab.unknown_words(question) if self.config.kind == "paper" else []

    def inputs(self, pooled: torch.Tensor, grid: torch.Tensor, prev_grid: torch.Tensor | None,
               questions: list[str]) -> dict:
        """The model's batch from image features (`prev_grid` only for a model that uses
        the previous frame)."""
        batch = {"pooled": pooled, "grid": grid}
        if prev_grid is not None:
            batch["prev_grid"] = prev_grid
        batch["tokens"], batch["lengths"] = self.vocab.batch(questions)
        if self.sentences is not None:
            batch["qvec"] = self.sentences(questions)
        return batch

    @torch.no_grad()
    def from_features(self, pooled: torch.Tensor, grid: torch.Tensor,
                      prev_grid: torch.Tensor | None, questions: list[str]) -> np.ndarray:
        """(N, n_answers) calibrated probabilities from image features."""
        return self.answer_features(pooled, grid, prev_grid, questions)[0]

    @torch.no_grad()
    def answer_features(self, pooled: torch.Tensor, grid: torch.Tensor,
                        prev_grid: torch.Tensor | None, questions: list[str]
                        ) -> tuple[np.ndarray, list[Evidence] | None]:
        """Calibrated probabilities (N, n_answers), questions far from every trained one
        refused (`vqa.refusal`), and for a grounding model each answer's evidence."""
        batch = self.inputs(pooled, grid, prev_grid, questions)
        evidence = None
        if self.grounding:
            out = self.model.outputs(batch)
            logits = out["logits"]
            evidence = decode(out["ground"], out["box"], out["objectness"], self.geometry)
        else:
            logits = self.head(batch)
        p = torch.softmax(logits / self.temperature, dim=1).numpy()
        if self.answer_types is not None:
            p = self.answer_types.apply(p, batch["qvec"])
        if self.refusal is not None:
            p = self.refusal.apply(p, batch["qvec"])
        return p, evidence

    def answer(self, frames: list[np.ndarray], questions: list[str],
               prev_frames: list[np.ndarray] | None = None
               ) -> tuple[np.ndarray, list[Evidence] | None]:
        """`probabilities`, with each answer's evidence where the model points."""
        prev = self.config.reads_prev_frame
        if prev_frames is None:
            prev_frames = frames
        pooled, grid = self._encode(list(frames) + (list(prev_frames) if prev else []))
        n = len(frames)
        return self.answer_features(pooled[:n], grid[:n], grid[n:] if prev else None,
                                    questions)

    def probabilities(self, frames: list[np.ndarray], questions: list[str],
                      prev_frames: list[np.ndarray] | None = None) -> np.ndarray:
        """(N, n_answers) calibrated probabilities."""
        return self.answer(frames, questions, prev_frames)[0]

    def explain(self, frame: np.ndarray, question: str, prev_frame: np.ndarray | None = None,
                k: int = 5) -> list[Answer]:
        p = self.probabilities([frame], [question], None if prev_frame is None
                               else [prev_frame])[0]
        top = np.argsort(-p)[:k]
        return [Answer(self.answers[i], float(p[i])) for i in top]
