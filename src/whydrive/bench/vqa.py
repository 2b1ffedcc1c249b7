"""VQA answer latency: one 640x480 frame and one question, batch 1, preprocessing (resize,
normalise), image encoder, model and softmax included.

Frames come as a stream, as on the car and in the dashboard: each call brings a new frame,
and the strong model's previous frame (three frames earlier) was encoded by an earlier call,
so its features come from the Explainer's cache. `cold` is the same with a fresh cache every
call (both frames through the CNN), for reference."""

from __future__ import annotations

import statistics
import time
from pathlib import Path

import numpy as np


def vqa_latency(model_dir: str | Path, runs: int = 60, warmup: int = 5,
                question: str = "Why is the car doing this?") -> dict:
    import torch

    torch.set_flush_denormal(True)
    from whydrive.vqa.explainer import Explainer

    ex = Explainer(model_dir)
    rng = np.random.default_rng(0)
    n = warmup + runs + 3
    frames = [rng.integers(0, 255, (480, 640, 3), dtype=np.uint8) for _ in range(n)]

    def series(cold: bool) -> list[float]:
        ex._features.clear()
        for k in range(3):
            ex.explain(frames[k], question)
        times = []
        for k in range(3, n):
            if cold:
                ex._features.clear()
            t0 = time.perf_counter()
            ex.explain(frames[k], question, prev_frame=frames[k - 3])
            if k >= 3 + warmup:
                times.append((time.perf_counter() - t0) * 1000.0)
        return sorted(times)

    times, cold = series(False), series(True)

    def p95(t: list[float]) -> float:
        return round(t[int(0.95 * (len(t) - 1))], 2)

    return {"model": ex.config.kind, "image_encoder": ex.config.image_encoder,
            "input_hw": list(ex.config.input_hw),
            "latency_ms_p50": round(statistics.median(times), 2),
            "latency_ms_p95": p95(times), "runs": runs,
            "cold_latency_ms_p50": round(statistics.median(cold), 2),
            "cold_latency_ms_p95": p95(cold),
            "torch_threads": torch.get_num_threads()}
