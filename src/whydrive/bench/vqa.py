"""VQA answer latency: one 640x480 frame and one question, batch 1, preprocessing (resize,
normalise), image encoder, model and softmax included."""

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
    frames = [rng.integers(0, 255, (480, 640, 3), dtype=np.uint8) for _ in range(4)]
    for k in range(warmup):
        ex.explain(frames[k % 4], question, prev_frame=frames[(k + 1) % 4])
    times = []
    for k in range(runs):
        t0 = time.perf_counter()
        ex.explain(frames[k % 4], question, prev_frame=frames[(k + 1) % 4])
        times.append((time.perf_counter() - t0) * 1000.0)
    times.sort()
    return {"model": ex.config.kind, "image_encoder": ex.config.image_encoder,
            "input_hw": list(ex.config.input_hw),
            "latency_ms_p50": round(statistics.median(times), 2),
            "latency_ms_p95": round(times[int(0.95 * (len(times) - 1))], 2), "runs": runs,
            "torch_threads": torch.get_num_threads()}
