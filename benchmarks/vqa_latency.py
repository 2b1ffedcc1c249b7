"""Prints one JSON line of VQA answer latency per checkpoint, batch 1 (whydrive.bench.vqa):
p50/p95 of a stream with a cached question, with a new question every call, and with no
feature cache, each the median over --repeats repeats.

    python benchmarks/vqa_latency.py MODEL_DIR [MODEL_DIR ...]
    python benchmarks/vqa_latency.py MODEL_DIR --compare     # torch and ONNX Runtime, one run
    python benchmarks/vqa_latency.py --synthetic --compare   # untrained faithful recipe

--synthetic times an untrained checkpoint of the faithful recipe (strong, Lite0, 5 heads, sky cut
0.4, 192x448; --encoder, --members, --input-hw change it), where no trained one is at hand.
"""

import argparse
import json
import tempfile

from whydrive.bench.vqa import synthetic_checkpoint, vqa_latency


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("models", nargs="*", help="checkpoint dirs")
    ap.add_argument("--runs", type=int, default=60, help="timed calls per series")
    ap.add_argument("--repeats", type=int, default=3, help="series per figure (median)")
    ap.add_argument("--compare", action="store_true",
                    help="measure torch and ONNX Runtime in the same run")
    ap.add_argument("--runtime", choices=["onnx", "torch"],
                    help="the image encoder's runtime (default: $WHYDRIVE_RUNTIME, else onnx)")
    ap.add_argument("--torch-threads", type=int, help="torch intra-op threads for the run")
    ap.add_argument("--stages", action="store_true", help="add each part's median ms")
    ap.add_argument("--synthetic", action="store_true",
                    help="time an untrained faithful-recipe checkpoint as well")
    ap.add_argument("--encoder", default="efficientnet-lite0", help="with --synthetic")
    ap.add_argument("--members", type=int, default=5, help="with --synthetic")
    ap.add_argument("--input-hw", type=int, nargs=2, default=(192, 448), help="with --synthetic")
    a = ap.parse_args(argv)
    runtimes = ("torch", "onnx") if a.compare else (a.runtime,) if a.runtime else None
    models = list(a.models)
    with tempfile.TemporaryDirectory(prefix="whydrive-synth-") as tmp:
        if a.synthetic:
            models.append(synthetic_checkpoint(tmp, members=a.members,
                                               image_encoder=a.encoder,
                                               input_hw=tuple(a.input_hw)))
        for model_dir in models or ["out/demo/vqa-strong-neutral"]:
            out = vqa_latency(model_dir, runs=a.runs, repeats=a.repeats, runtimes=runtimes,
                              torch_threads=a.torch_threads, stages=a.stages)
            out["model_dir"] = str(model_dir)  # `model` is the kind; two models share one
            if a.synthetic and str(model_dir) == str(models[-1]):
                out["synthetic"] = True
            print(json.dumps(out), flush=True)


if __name__ == "__main__":
    main()
