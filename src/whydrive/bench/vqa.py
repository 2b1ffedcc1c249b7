"""VQA answer latency: one 640x480 frame and one question, batch 1, preprocessing (resize,
normalise), image encoder, model and softmax included.

Frames come as a stream, as on the car and in the dashboard: each call brings a new frame,
and the strong model's previous frame (three frames earlier) was encoded by an earlier call,
so its features come from the Explainer's cache. Three series:

- `latency`: the stream, one fixed question (its sentence encoding is memoised);
- `cold_question`: the stream, and every call asks a question never asked before, so the
  sentence encoder (MiniLM) runs each call;
- `cold`: a fresh feature cache every call (both frames through the CNN), for reference.

Each series is measured `repeats` times; the figures are the medians over the repeats of
each repeat's p50 / p95. `*_cpu_ms_p50` is the process's CPU time per call (all threads):
on a machine shared with other jobs it moves far less than the wall clock, and for one
thread it is what a quiet core would take. `load_average_1m` (before, after) says how shared
the machine was. With several runtimes (`runtimes=("torch", "onnx")`) their series
alternate within each repeat, so that background load falls on both alike and the ratio is
a fair one."""

from __future__ import annotations

import itertools
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

SERIES = ("latency", "cold_question_latency", "cold_latency")
_fresh = itertools.count()


def _new_question() -> str:
    # A varying number changes the text (so the memo misses) but not its token count much.
    return f"Why is the car doing this {next(_fresh)} metres ahead?"


def _p95(t: list[float]) -> float:
    t = sorted(t)
    return t[int(0.95 * (len(t) - 1))]


def _series(ex, frames: list[np.ndarray], kind: str, warmup: int, question: str
            ) -> tuple[list[float], list[float]]:
    """Wall-clock and process CPU ms of each timed call."""
    ex._features.clear()
    for k in range(3):
        ex.explain(frames[k], question)
    times, cpu = [], []
    for k in range(3, len(frames)):
        if kind == "cold_latency":
            ex._features.clear()
        q = _new_question() if kind == "cold_question_latency" else question
        t0, c0 = time.perf_counter(), time.process_time()
        ex.explain(frames[k], q, prev_frame=frames[k - 3])
        if k >= 3 + warmup:
            times.append((time.perf_counter() - t0) * 1000.0)
            cpu.append((time.process_time() - c0) * 1000.0)
    return times, cpu


def _stages(ex, frame: np.ndarray, question: str, n: int = 20) -> dict:
    """Median ms of each part of one streamed answer, measured alone."""
    import torch

    def med(fn) -> float:
        fn()
        ts = []
        for _ in range(n):
            t0 = time.perf_counter()
            fn()
            ts.append((time.perf_counter() - t0) * 1000.0)
        return round(statistics.median(ts), 2)

    enc = ex.encoder
    pooled, grid = enc.encode([frame])
    prev = grid if ex.config.reads_prev_frame else None
    out = {"preprocess_ms": med(lambda: enc.preprocess([frame])),
           "encoder_ms": med(lambda: enc.encode([frame])),
           "head_ms": med(lambda: ex.from_features(pooled, grid, prev, [question]))}
    if ex.sentences is not None:
        out["new_question_ms"] = med(lambda: ex.sentences([_new_question()]))
    out["encoder_ms"] = round(out["encoder_ms"] - out["preprocess_ms"], 2)
    out["torch_threads"] = torch.get_num_threads()
    return out


def vqa_latency(model_dir: str | Path, runs: int = 60, warmup: int = 5,
                question: str = "Why is the car doing this?", repeats: int = 3,
                runtimes: tuple[str, ...] | None = None, torch_threads: int | None = None,
                stages: bool = False) -> dict:
    """Latency figures of one checkpoint, as one JSON-ready dict.

    `runtimes`: the runtimes to measure in the same run, onnx and/or torch (the image
    encoder's, MiniLM's and the strong model's heads'; default: the one $WHYDRIVE_RUNTIME
    selects, else onnx). The top-level figures are the last runtime's;
    with several, each runtime's figures are under its name too, and `speedup` is the
    first runtime's figures over the last's. `torch_threads`: set torch's intra-op threads
    for the run (restored after). `stages`: add each part's median ms alone."""
    import torch

    from whydrive.vqa.explainer import Explainer
    from whydrive.vqa.onnx_encoder import chosen_runtime, runtime_of

    if runs < 1 or repeats < 1:
        raise ValueError(f"runs is {runs} and repeats {repeats}, expected both >= 1")
    runtimes = tuple(chosen_runtime(r) for r in (runtimes or (None,)))
    threads_before = torch.get_num_threads()
    if torch_threads is not None:
        torch.set_num_threads(torch_threads)
    denormal_before = torch.set_flush_denormal(True)
    try:
        explainers = {rt: Explainer(model_dir, runtime=rt) for rt in runtimes}
        rng = np.random.default_rng(0)
        frames = [rng.integers(0, 255, (480, 640, 3), dtype=np.uint8)
                  for _ in range(warmup + runs + 3)]
        p50s: dict[str, dict[str, list[float]]] = {rt: {s: [] for s in SERIES}
                                                   for rt in runtimes}
        p95s: dict[str, dict[str, list[float]]] = {rt: {s: [] for s in SERIES}
                                                   for rt in runtimes}
        cpus: dict[str, dict[str, list[float]]] = {rt: {s: [] for s in SERIES}
                                                   for rt in runtimes}
        load_before = os.getloadavg()[0]
        for _ in range(repeats):
            for kind in SERIES:
                for rt, ex in explainers.items():
                    t, c = _series(ex, frames, kind, warmup, question)
                    p50s[rt][kind].append(statistics.median(t))
                    p95s[rt][kind].append(_p95(t))
                    cpus[rt][kind].append(statistics.median(c))
        per: dict[str, dict] = {}
        for rt, ex in explainers.items():
            d: dict = {"runtime": runtime_of(ex.encoder),
                       "runtimes": {"image_encoder": runtime_of(ex.encoder),
                                    "question_encoder": None if ex.sentences is None
                                    else runtime_of(ex.sentences),
                                    "head": runtime_of(ex.head)},
                       "ort_threads": getattr(ex.encoder, "threads", None)}
            for kind in SERIES:
                d[f"{kind}_ms_p50"] = round(statistics.median(p50s[rt][kind]), 2)
                d[f"{kind}_ms_p95"] = round(statistics.median(p95s[rt][kind]), 2)
                d[f"{kind}_ms_p95_repeats"] = [round(x, 2) for x in p95s[rt][kind]]
                d[f"{kind}_cpu_ms_p50"] = round(statistics.median(cpus[rt][kind]), 2)
            if stages:
                d["stages"] = _stages(ex, frames[-1], question)
            per[rt] = d
        ex = explainers[runtimes[-1]]
        cfg = ex.config
        out = {"model": cfg.kind, "image_encoder": cfg.image_encoder,
               "input_hw": list(cfg.input_hw), "crop_top": cfg.crop_top,
               "members": int(ex.ckpt.get("members", 1)), **per[runtimes[-1]],
               "runs": runs, "repeats": repeats,
               "median_of": f"{repeats} repeats of {runs} calls (p50 and p95 per repeat)",
               "torch_threads": torch.get_num_threads(),
               "load_average_1m": [round(load_before, 2), round(os.getloadavg()[0], 2)]}
        if len(runtimes) > 1:
            out.update({rt: per[rt] for rt in runtimes})
            first, last = per[runtimes[0]], per[runtimes[-1]]
            keys = [f"{kind}_{q}" for kind in SERIES for q in ("ms_p50", "ms_p95", "cpu_ms_p50")]
            out["speedup"] = {k: round(first[k] / last[k], 2) for k in keys}
            out["speedup_of"] = f"{runtimes[0]} / {runtimes[-1]}"
        return out
    finally:
        torch.set_num_threads(threads_before)
        torch.set_flush_denormal(denormal_before)


def synthetic_checkpoint(out: str | Path | None = None, kind: str = "strong",
                         members: int = 5, n_answers: int = 40, seed: int = 0,
                         **model_kw) -> Path:
    """An untrained checkpoint of the given architecture (random weights), for timing
    where no trained one is at hand: latency does not depend on what the weights are.
    `model_kw` goes to ModelConfig (default: the faithful recipe's crop_top 0.4 and input
    192x448). Returns the directory."""
    import torch

    from whydrive.config import to_dict
    from whydrive.vqa.checkpoint import (
        CHECKPOINT_FILE,
        CHECKPOINT_FORMAT,
        CHECKPOINT_VERSION,
        Ensemble,
        build_model,
    )
    from whydrive.vqa.data import Vocabulary
    from whydrive.vqa.recipes import config_for

    model_kw = {"crop_top": 0.4, "input_hw": (192, 448), **model_kw}
    cfg = config_for(kind, **model_kw)
    h, w = cfg.input_hw
    grid_hw = (-(-h // 32), -(-w // 32))  # EfficientNet-Lite's stride-32 grid
    from whydrive.vqa.encoders import make_image_encoder

    channels = make_image_encoder(cfg.image_encoder, cfg.input_hw).channels
    vocab = Vocabulary(["why", "is", "the", "car", "doing", "this"])
    torch.manual_seed(seed)
    ms = [build_model(cfg, channels, grid_hw, vocab, n_answers) for _ in range(members)]
    model = ms[0] if members == 1 else Ensemble(ms)
    out = Path(out) if out is not None else Path(tempfile.mkdtemp(prefix="whydrive-synth-"))
    out.mkdir(parents=True, exist_ok=True)
    ckpt = {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION,
            "model_config": to_dict(cfg), "train_config": {}, "seed": seed,
            "vocab": vocab.tokens, "answers": [f"answer {i}" for i in range(n_answers)],
            "image_channels": channels, "grid_hw": list(grid_hw), "temperature": 1.0,
            "state_dict": model.state_dict(), "history": [], "best_epoch": -1,
            "members": members, "dataset": "synthetic", "prev_offset_s": 0.3}
    torch.save(ckpt, out / CHECKPOINT_FILE)
    return out
