"""Prints {"model", "latency_ms_p50", "latency_ms_p95"} for a VQA checkpoint, batch 1.

    python benchmarks/vqa_latency.py MODEL_DIR [MODEL_DIR ...]
"""

import json
import sys

from whydrive.bench.vqa import vqa_latency

if __name__ == "__main__":
    for model_dir in sys.argv[1:] or ["out/demo/vqa-strong-neutral"]:
        print(json.dumps(vqa_latency(model_dir)))
