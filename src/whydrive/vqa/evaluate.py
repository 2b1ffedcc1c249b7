"""Evaluation: accuracy with its confidence interval, per category (the paper's Table III),
confusion, calibration (ECE, reliability diagram), the mean top-answer softmax score per
category (Fig. 7), top-5 answers on an example frame of each category (Figs. 1 and 6), and
the baselines that show where answers come from: question-only and image-only models
trained the same way, and the majority answer.
"""

from __future__ import annotations

import itertools
import json
import math
from collections import Counter
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from whydrive.config import from_dict
from whydrive.dataset.protocols import maneuver_of_answer
from whydrive.vqa.checkpoint import load_checkpoint
from whydrive.vqa.data import FeatureCache, Item, Vocabulary, read_split
from whydrive.vqa.encoders import SentenceEmbeddings, load_rgb
from whydrive.vqa.models import ModelConfig
from whydrive.vqa.onnx_encoder import make_runtime_image_encoder
from whydrive.vqa.recipes import TrainConfig, baseline
from whydrive.vqa.train import Batcher, examples, train_vqa
from whydrive.world.maneuver import MANEUVERS

CATEGORY_LABELS = {"go_straight": "Go straight", "turn_left": "Turn left",
                   "turn_left_at_junction": "Turn left at T-junction",
                   "turn_right": "Turn right",
                   "turn_right_at_junction": "Turn right at T-junction"}


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval for k successes in n trials."""
    if n == 0:
        return (0.0, 0.0)
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (max(0.0, c - h), min(1.0, c + h))


def segment_bootstrap(correct: np.ndarray, segments: list[str], reps: int = 2000,
                      seed: int = 0) -> tuple[float, float]:
    """95% interval of accuracy when whole segments, not frames, are resampled.

    Frames of one maneuver segment share their view, their lighting and mostly their answer:
    a model that misreads one bend misreads its frames together. Wilson's interval treats
    them as independent, so it is too narrow for a fresh drive; resampling segments is what
    a new set of drives would vary."""
    if not len(correct):
        return (0.0, 0.0)
    names = sorted(set(segments))
    index = {s: i for i, s in enumerate(names)}
    seg = np.array([index[s] for s in segments])
    k = np.bincount(seg, weights=correct.astype(float), minlength=len(names))
    n = np.bincount(seg, minlength=len(names)).astype(float)
    rng = np.random.default_rng(seed)
    draw = rng.integers(0, len(names), (reps, len(names)))
    acc = k[draw].sum(1) / n[draw].sum(1)
    return (float(np.quantile(acc, 0.025)), float(np.quantile(acc, 0.975)))


def expected_calibration_error(conf: np.ndarray, correct: np.ndarray, bins: int = 10
                               ) -> tuple[float, list[dict]]:
    edges = np.linspace(0.0, 1.0, bins + 1)
    ece, table = 0.0, []
    for lo, hi in itertools.pairwise(edges):
        m = (conf > lo) & (conf <= hi) if lo > 0 else (conf >= lo) & (conf <= hi)
        if m.any():
            gap = abs(conf[m].mean() - correct[m].mean())
            ece += m.mean() * gap
            table.append({"lo": float(lo), "hi": float(hi), "n": int(m.sum()),
                          "confidence": float(conf[m].mean()),
                          "accuracy": float(correct[m].mean())})
    return float(ece), table


def batcher_for(model, ckpt: dict, data: Path, items: list[Item], progress: bool = True
                ) -> tuple[Batcher, list]:
    """A checkpoint's batcher over a dataset's feature cache, the features of `items` (and
    their previous frames where the model reads them) computed; and `items` as examples."""
    cfg = model.cfg
    vocab = Vocabulary.from_tokens(ckpt["vocab"])
    encoder = make_runtime_image_encoder(cfg.image_encoder, tuple(cfg.input_hw),
                                         cfg.vgg_weights, cfg.crop_top)
    cache = FeatureCache(data, encoder)
    exs = examples(items, False)
    need = {e.image for e in exs} | ({e.prev for e in exs} if cfg.reads_prev_frame else set())
    cache.ensure(sorted(need), progress=progress)
    return Batcher(cfg, cache, vocab, ckpt["answers"],
                   SentenceEmbeddings() if cfg.kind == "strong" else None), exs


def predict(model, ckpt: dict, data: Path, items: list[Item], progress: bool = True
            ) -> np.ndarray:
    """Calibrated probabilities for `items` of a dataset, through its feature cache."""
    batcher, exs = batcher_for(model, ckpt, data, items, progress)
    out = []
    with torch.no_grad():
        for i in range(0, len(exs), 256):
            out.append(torch.softmax(model(batcher(exs[i:i + 256])) / ckpt["temperature"], 1))
    return torch.cat(out).numpy()


def score(items: list[Item], probs: np.ndarray, answers: list[str]) -> dict:
    pred = [answers[i] for i in probs.argmax(1)]
    correct = np.array([p == it.answer for p, it in zip(pred, items, strict=True)])
    conf = probs.max(1)
    n = len(items)
    cats = [m.value for m in MANEUVERS]
    per_cat, counts, mean_top = {}, {}, {}
    confusion = np.zeros((len(cats), len(cats) + 1), dtype=int)
    for c in cats:
        idx = [i for i, it in enumerate(items) if it.category == c]
        counts[c] = {"correct": int(correct[idx].sum()) if idx else 0, "total": len(idx)}
        per_cat[c] = float(correct[idx].mean()) if idx else None
        mean_top[c] = float(conf[idx].mean()) if idx else None
    for it, p in zip(items, pred, strict=True):
        m = maneuver_of_answer(p)
        confusion[cats.index(it.category), cats.index(m.value) if m else len(cats)] += 1
    ece, bins = expected_calibration_error(conf, correct.astype(float))
    k = int(correct.sum())
    res = {"n": n, "accuracy": k / n if n else 0.0, "correct": k,
           "per_category": per_cat, "per_category_counts": counts,
           "confusion": confusion[:, :len(cats)].tolist(),
           "confusion_other": confusion[:, len(cats)].tolist(),
           "ci95": list(wilson(k, n)),
           "ci95_segments": list(segment_bootstrap(correct, [it.segment for it in items])),
           "segments": len({it.segment for it in items}), "ece": ece, "reliability": bins,
           "mean_top_score": mean_top}
    false_idx = [i for i, it in enumerate(items) if not it.premise_true]
    if false_idx:
        true_idx = [i for i, it in enumerate(items) if it.premise_true]
        res["false_premise_corrected"] = float(correct[false_idx].mean())
        res["true_premise_answered"] = float(correct[true_idx].mean()) if true_idx else None
    res["per_town"] = {t: float(correct[[i for i, it in enumerate(items) if it.town == t]].mean())
                       for t in sorted({it.town for it in items})}
    res["by_question_type"] = {t: float(correct[[i for i, it in enumerate(items)
                                                 if it.qtype == t]].mean())
                               for t in sorted({it.qtype for it in items})}
    return res


def evaluate_vqa(model_dir: str | Path, data: str | Path, split: str = "test",
                 out: str | Path | None = None, baselines: bool = True,
                 train_data: str | Path | None = None, progress: bool = True,
                 which_baselines: tuple[str, ...] = ("question_only", "image_only")) -> dict:
    """Score a checkpoint on a split, train and score its baselines (`which_baselines`,
    and the majority answer), write the report."""
    model, ckpt = load_checkpoint(model_dir)
    data = Path(data)
    items = read_split(data, split)
    answers = ckpt["answers"]
    probs = predict(model, ckpt, data, items, progress)
    res = score(items, probs, answers)
    res["model"] = model.cfg.kind
    res["split"] = split
    if baselines:
        tdata = Path(train_data or ckpt["dataset"])
        tcfg = from_dict(TrainConfig, ckpt["train_config"])
        mcfg = from_dict(ModelConfig, ckpt["model_config"])
        res["baselines"] = {}
        for which in which_baselines:
            # An image-only model has nothing but the image: swapping it would be noise. A
            # baseline trains one answer head: it shows where the answers come from, and
            # the model's extra heads would multiply its cost, not change that. It trains
            # from scratch, even for a fine-tuned model (`init`): what the questions alone
            # (or the images alone) give on this data.
            bt = replace(tcfg, members=1, init=None)
            bt = replace(bt, image_swap=0.0) if which == "image_only" else bt
            b = train_vqa(tdata, "", baseline(mcfg, which), bt, progress=progress, save=False)
            from whydrive.vqa.checkpoint import model_from_checkpoint

            bm = model_from_checkpoint(b)
            res["baselines"][which] = score(items, predict(bm, b, data, items, progress),
                                            b["answers"])["accuracy"]
        train_answers = Counter(i.answer for i in read_split(tdata, tcfg.split))
        top = train_answers.most_common(1)[0][0]
        res["baselines"]["majority"] = sum(i.answer == top for i in items) / max(len(items), 1)
    if out is not None:
        write_report(Path(out), res, items, probs, answers, data)
    return res


def _table_iii(res: dict) -> list[str]:
    lines = ["| Action category | Correct / total |", "|---|---|"]
    for c, lab in CATEGORY_LABELS.items():
        cc = res["per_category_counts"][c]
        lines.append(f"| {lab} | {cc['correct']}/{cc['total']} |")
    lines.append(f"| **Total** | **{res['correct']}/{res['n']}** |")
    return lines


def write_report(out: Path, res: dict, items: list[Item], probs: np.ndarray,
                 answers: list[str], data: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    cats = [m.value for m in MANEUVERS]
    # Confusion matrix.
    fig, ax = plt.subplots(figsize=(5.5, 4.5))
    cm = np.array(res["confusion"])
    ax.imshow(cm, cmap="Blues")
    for i in range(cm.shape[0]):
        for j in range(cm.shape[1]):
            ax.text(j, i, cm[i, j], ha="center", va="center", fontsize=8)
    ax.set_xticks(range(len(cats)), [CATEGORY_LABELS[c] for c in cats], rotation=35,
                  ha="right", fontsize=7)
    ax.set_yticks(range(len(cats)), [CATEGORY_LABELS[c] for c in cats], fontsize=7)
    ax.set_xlabel("category of the predicted answer")
    ax.set_ylabel("true category")
    fig.tight_layout()
    fig.savefig(out / "confusion.png", dpi=120)
    plt.close(fig)
    # Reliability diagram.
    fig, ax = plt.subplots(figsize=(4.5, 4.5))
    rel = res["reliability"]
    ax.plot([0, 1], [0, 1], "k--", lw=0.8)
    ax.bar([(b["lo"] + b["hi"]) / 2 for b in rel], [b["accuracy"] for b in rel], width=0.09,
           alpha=0.7, label="accuracy")
    ax.plot([b["confidence"] for b in rel], [b["accuracy"] for b in rel], "o-", color="C3",
            label="mean confidence")
    ax.set_xlabel("confidence (top softmax)")
    ax.set_ylabel("accuracy")
    ax.set_title(f"ECE {res['ece']:.3f}")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "reliability.png", dpi=120)
    plt.close(fig)
    # Mean top-answer softmax score per category (Fig. 7).
    fig, ax = plt.subplots(figsize=(6, 3.2))
    vals = [res["mean_top_score"][c] or 0.0 for c in cats]
    ax.bar(range(len(cats)), vals, color="C0")
    ax.set_xticks(range(len(cats)), [CATEGORY_LABELS[c] for c in cats], rotation=20,
                  ha="right", fontsize=7)
    ax.set_ylim(0, 1)
    ax.set_ylabel("mean top softmax score")
    fig.tight_layout()
    fig.savefig(out / "mean_top_score.png", dpi=120)
    plt.close(fig)
    # Top-5 answers on an example frame of each category (Figs. 1 and 6).
    fig, axes = plt.subplots(len(cats), 2, figsize=(10, 2.3 * len(cats)),
                             gridspec_kw={"width_ratios": [1, 1.6]})
    for r, c in enumerate(cats):
        idx = next((i for i, it in enumerate(items) if it.category == c), None)
        axes[r][0].axis("off")
        if idx is None:
            axes[r][1].axis("off")
            continue
        axes[r][0].imshow(load_rgb(data / items[idx].image))
        axes[r][0].set_title(f"Q: {items[idx].question}", fontsize=7)
        top = np.argsort(-probs[idx])[:5]
        labels = [_short(answers[k]) for k in top][::-1]
        axes[r][1].barh(range(5), probs[idx][top][::-1],
                        color=["C2" if answers[k] == items[idx].answer else "C7"
                               for k in top][::-1])
        axes[r][1].set_yticks(range(5), labels, fontsize=6)
        axes[r][1].set_xlim(0, 1)
        axes[r][1].tick_params(axis="x", labelsize=6)
    fig.tight_layout()
    fig.savefig(out / "top5_examples.png", dpi=110)
    plt.close(fig)
    lines = [f"# VQA evaluation: `{res['model']}` model on split `{res['split']}`", "",
             f"Accuracy **{res['accuracy']:.3f}** ({res['correct']}/{res['n']}), 95% CI "
             f"[{res['ci95'][0]:.3f}, {res['ci95'][1]:.3f}] over frames"
             + (f", [{res['ci95_segments'][0]:.3f}, {res['ci95_segments'][1]:.3f}] resampling "
                f"its {res['segments']} segments" if "ci95_segments" in res else "")
             + f", ECE {res['ece']:.3f}. By town: "
             + ", ".join(f"{t} {a:.3f}" for t, a in res.get("per_town", {}).items()) + ".", "",
             "## Table III layout", "", *_table_iii(res), ""]
    if "baselines" in res:
        lines += ["## Where the answers come from", "", "| model | accuracy |", "|---|---|",
                  f"| {res['model']} | {res['accuracy']:.3f} |"]
        lines += [f"| {k.replace('_', ' ')} | {v:.3f} |" for k, v in res["baselines"].items()]
        lines.append("")
    if "false_premise_corrected" in res:
        lines += [f"False-premise questions corrected: {res['false_premise_corrected']:.3f}; "
                  f"true-premise questions answered: {res['true_premise_answered']:.3f}.", ""]
    lines += ["## Figures", "", "![confusion](confusion.png)", "![reliability](reliability.png)",
              "![mean top score](mean_top_score.png)", "![top-5](top5_examples.png)", ""]
    (out / "report.md").write_text("\n".join(lines))
    (out / "metrics.json").write_text(json.dumps(res, indent=1))
    return out / "report.md"


def _short(a: str, n: int = 60) -> str:
    return a if len(a) <= n else a[:n - 1] + "…"
