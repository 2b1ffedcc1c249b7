"""Evaluation on a scene dataset (`dataset build --protocol scene`).

NuScenes-QA's layout: one row per question family, the model beside the baselines that
show where its answers come from (question-only and image-only models trained the same
way; the family's majority answer in the training split, and beside it the share of the
split's own most common answer, the most a constant answer could score there: a training
split balanced differently from the test split, as its counterfactual frames make it,
lets a question-only model beat the first but never the second). Besides accuracy: the confusion
of causes (the `cause` family: logged cause against the cause the answer names), grounding
(the pointing game and box IoU on questions about an object, `vqa.grounding`), refusals
(unanswerable questions refused, answerable ones refused wrongly) and calibration (ECE)
per family.
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from whydrive.config import from_dict
from whydrive.dataset.scene import CAUSE_ANSWER, FAMILIES, REFUSAL
from whydrive.vqa.answer_types import AnswerTypes
from whydrive.vqa.checkpoint import load_checkpoint, model_from_checkpoint
from whydrive.vqa.data import Item, read_split
from whydrive.vqa.encoders import load_rgb
from whydrive.vqa.evaluate import (
    batcher_for,
    expected_calibration_error,
    segment_bootstrap,
    wilson,
)
from whydrive.vqa.grounding import Evidence, GridGeometry, decode, iou, pointing_hit
from whydrive.vqa.models import ModelConfig
from whydrive.vqa.recipes import TrainConfig, baseline
from whydrive.vqa.refusal import RefusalModel
from whydrive.vqa.train import train_vqa

CAUSES = ("red_light", "lead_car", "pedestrian", "parked_car", "curve", "none")
_CAUSE_OF_ANSWER = {a: c for c, a in CAUSE_ANSWER.items()}


def cause_of_answer(answer: str) -> str | None:
    """The cause a `cause` answer names (the premise family's correction names it too)."""
    if answer in _CAUSE_OF_ANSWER:
        return _CAUSE_OF_ANSWER[answer]
    if answer.startswith("Not for ") and ": because " in answer:
        rest = "B" + answer.split(": b", 1)[1]
        return _CAUSE_OF_ANSWER.get(rest)
    return None


def is_scene_dataset(data: str | Path) -> bool:
    info = Path(data) / "meta" / "info.json"
    return info.exists() and json.loads(info.read_text()).get("protocol") == "scene"


def geometry_of(ckpt: dict) -> GridGeometry | None:
    cfg = from_dict(ModelConfig, ckpt["model_config"])
    if not cfg.grounding or "frame_hw" not in ckpt:
        return None
    return GridGeometry(tuple(ckpt["frame_hw"]), cfg.crop_top,
                        cfg.pointer_hw(tuple(ckpt["grid_hw"])))


def predict_scene(model, ckpt: dict, data: Path, items: list[Item], progress: bool = True
                  ) -> tuple[np.ndarray, list[Evidence] | None]:
    """Calibrated probabilities (with the far-question refusal where the model has one)
    and, for a grounding model, each item's evidence."""
    cfg = model.cfg
    batcher, exs = batcher_for(model, ckpt, data, items, progress)
    refusal = RefusalModel.from_dict(ckpt["refusal"]) if ckpt.get("refusal") and \
        cfg.use_question else None
    types = AnswerTypes.from_dict(ckpt["answer_types"]) if ckpt.get("answer_types") and \
        cfg.use_question else None
    geo = geometry_of(ckpt) if cfg.use_image else None
    probs, evidence = [], []
    with torch.no_grad():
        for i in range(0, len(exs), 256):
            b = batcher(exs[i:i + 256])
            out = model.outputs(b) if geo is not None else {"logits": model(b)}
            p = torch.softmax(out["logits"] / ckpt["temperature"], 1).numpy()
            if types is not None:
                p = types.apply(p, b["qvec"])
            if refusal is not None:
                p = refusal.apply(p, b["qvec"])
            probs.append(p)
            if geo is not None:
                evidence += decode(out["ground"], out["box"], out["objectness"], geo)
    return np.concatenate(probs), (evidence if geo is not None else None)


def score_scene(items: list[Item], probs: np.ndarray, answers: list[str],
                evidence: list[Evidence] | None = None) -> dict:
    pred = [answers[i] for i in probs.argmax(1)]
    correct = np.array([p == it.answer for p, it in zip(pred, items, strict=True)])
    conf = probs.max(1)
    n, k = len(items), int(correct.sum())
    res: dict = {"n": n, "correct": k, "accuracy": k / n if n else 0.0,
                 "ci95": list(wilson(k, n)),
                 "ci95_segments": list(segment_bootstrap(correct, [i.segment for i in items])),
                 "segments": len({i.segment for i in items})}
    ece, bins = expected_calibration_error(conf, correct.astype(float))
    res["ece"], res["reliability"] = ece, bins
    fams = [f for f in FAMILIES if any(i.family == f for i in items)]
    res["per_family"] = {}
    for f in fams:
        idx = np.array([i for i, it in enumerate(items) if it.family == f])
        fe, _ = expected_calibration_error(conf[idx], correct[idx].astype(float))
        res["per_family"][f] = {"n": len(idx), "accuracy": float(correct[idx].mean()),
                                "ece": fe, "mean_confidence": float(conf[idx].mean())}
    # Causes: the cause family's logged cause against the cause its answer names.
    conf_m = np.zeros((len(CAUSES), len(CAUSES) + 1), dtype=int)
    for it, p in zip(items, pred, strict=True):
        if it.family == "cause" and it.cause in CAUSES:
            c = cause_of_answer(p)
            conf_m[CAUSES.index(it.cause), CAUSES.index(c) if c in CAUSES else len(CAUSES)] += 1
    res["cause_confusion"] = {"labels": list(CAUSES), "matrix": conf_m[:, :-1].tolist(),
                              "other": conf_m[:, -1].tolist()}
    # Refusals.
    refused = np.array([p == REFUSAL for p in pred])
    un = np.array([it.family == "unanswerable" for it in items])
    res["refusal"] = {"unanswerable_refused": float(refused[un].mean()) if un.any() else None,
                      "answerable_refused": float(refused[~un].mean()) if (~un).any()
                      else None, "unanswerable": int(un.sum()), "answerable": int((~un).sum())}
    if evidence is not None:
        res["grounding"] = grounding_scores(items, evidence)
    town = np.array([it.town for it in items])
    family = np.array([it.family for it in items])
    res["per_town"] = {t: float(correct[town == t].mean()) for t in sorted(set(town))}
    # A scene test split holds the training town's held-out episodes beside the test town's;
    # the bars are for the town never trained on, so each family is also scored per town.
    res["per_town_family"] = {
        t: {f: {"n": int(m.sum()), "accuracy": float(correct[m].mean())}
            for f in fams if (m := (town == t) & (family == f)).any()}
        for t in res["per_town"]}
    return res


def grounding_scores(items: list[Item], evidence: list[Evidence]) -> dict:
    """The pointing game (15 px tolerance, and strict) and box IoU on the items whose answer
    is about an object with a box, overall and per family; objectness as a detector of
    such items."""
    rows = [(it, ev) for it, ev in zip(items, evidence, strict=True) if it.box is not None]
    out: dict = {"questions": len(rows)}
    if not rows:
        return out

    def stats(rs) -> dict:
        hit = [pointing_hit(ev.point, it.box) for it, ev in rs]
        strict = [pointing_hit(ev.point, it.box, 0.0) for it, ev in rs]
        ious = [iou(ev.box, it.box) for it, ev in rs]
        return {"n": len(rs), "pointing": float(np.mean(hit)),
                "pointing_strict": float(np.mean(strict)),
                "iou_at_least_0.5": float(np.mean([v >= 0.5 for v in ious])),
                "mean_iou": float(np.mean(ious))}

    out.update(stats(rows))
    out["per_family"] = {f: stats([r for r in rows if r[0].family == f])
                         for f in FAMILIES if any(r[0].family == f for r in rows)}
    has = np.array([it.box is not None for it in items])
    p = np.array([ev.p_object for ev in evidence])
    out["objectness_accuracy"] = float(((p > 0.5) == has).mean())
    return out


def baseline_train_config(tcfg: TrainConfig) -> TrainConfig:
    """How a scene baseline trains beside a model trained with `tcfg`: one head, from
    scratch, no image swap."""
    return replace(tcfg, members=1, image_swap=0.0, init=None)


def baseline_model(model_dir: Path, data: Path, mcfg: ModelConfig, tcfg: TrainConfig,
                   which: str, progress: bool):
    """A baseline trained like the model, kept beside it (`MODEL/baselines/WHICH`) and used
    again while its configs and dataset are the same: a scene baseline trains for as long
    as the model."""
    where = (model_dir.parent if model_dir.suffix == ".pt" else model_dir) / "baselines" / which
    if (where / "model.pt").exists():
        bm, b = load_checkpoint(where)
        # Compared as configs, so that fields added since (their defaults) still match.
        if from_dict(ModelConfig, b["model_config"]) == mcfg and \
                from_dict(TrainConfig, b["train_config"]) == tcfg and b["dataset"] == str(data):
            return bm, b
    b = train_vqa(data, where, mcfg, tcfg, progress=progress, save=True)
    return model_from_checkpoint(b), b


def evaluate_scene(model_dir: str | Path, data: str | Path, split: str = "test",
                   out: str | Path | None = None, baselines: bool = True,
                   train_data: str | Path | None = None, progress: bool = True) -> dict:
    model, ckpt = load_checkpoint(model_dir)
    data = Path(data)
    items = read_split(data, split)
    if not any(it.family for it in items):
        raise ValueError(f"{data / (split + '.csv')}: no Family column; expected a scene "
                         f"dataset (`dataset build --protocol scene`)")
    probs, evidence = predict_scene(model, ckpt, data, items, progress)
    res = score_scene(items, probs, ckpt["answers"], evidence)
    res.update(model=model.cfg.kind, split=split, grounding_head=evidence is not None)
    tdata = Path(train_data or ckpt["dataset"])
    tcfg = from_dict(TrainConfig, ckpt["train_config"])
    train_items = read_split(tdata, tcfg.split)
    for f, row in res["per_family"].items():
        top = Counter(i.answer for i in train_items if i.family == f).most_common(1)
        fam_items = [i for i in items if i.family == f]
        row["majority"] = (sum(i.answer == top[0][0] for i in fam_items) / len(fam_items)
                           if top else 0.0)
        row["split_majority"] = (Counter(i.answer for i in fam_items).most_common(1)[0][1]
                                 / len(fam_items))
    from whydrive.dataset.scene_build import OBJECTS_FILE

    if model.cfg.object_density and (data / OBJECTS_FILE).is_file():
        res["density"] = density_scores(model, ckpt, data, items)
    if baselines:
        mcfg = from_dict(ModelConfig, ckpt["model_config"])
        res["baselines"] = {}
        for which in ("question_only", "image_only"):
            bt = baseline_train_config(tcfg)
            bm, b = baseline_model(Path(model_dir), tdata, baseline(mcfg, which), bt, which,
                                   progress)
            bp, _ = predict_scene(bm, b, data, items, progress)
            bres = score_scene(items, bp, b["answers"])
            res["baselines"][which] = bres["accuracy"]
            for f, row in res["per_family"].items():
                row[which] = bres["per_family"][f]["accuracy"]
        for key in ("majority", "split_majority"):
            res["baselines"][key] = float(np.mean([
                res["per_family"][it.family][key] for it in items]))
    if out is not None:
        write_scene_report(Path(out), res, items, probs, ckpt["answers"], evidence, data)
    return res


def density_scores(model, ckpt: dict, data: Path, items: list[Item]) -> dict:
    """An object-density model's maps against the dataset's objects (`vqa.density`), on
    the split's frames: per kind, the mean absolute error of the maps' sums, and how often
    the sum rounded is the listed count, capped as the count questions cap it ("3 or
    more") and exactly. Tells the density head's counting from the answer head's reading
    of it."""
    from whydrive.vqa.density import DENSITY_KINDS, count_scores, listed_counts, read_objects

    objects = read_objects(data)
    images = sorted({it.image for it in items if it.image in objects})
    batcher, _ = batcher_for(model, ckpt, data, [], progress=False)
    batcher.cache.ensure(images, progress=False)
    members = list(model.members) if hasattr(model, "members") else [model]
    sums = []
    with torch.no_grad():
        for i in range(0, len(images), 128):
            _, grid = batcher.cache.get(images[i:i + 128])
            sums.append(torch.stack([m.density_map(m.attention.cells(grid)).sum(2)
                                     for m in members]).mean(0))
    got = torch.cat(sums).numpy() if sums else np.zeros((0, len(DENSITY_KINDS)))
    return {"frames": len(images), **count_scores(got, listed_counts(objects, images))}


def write_scene_report(out: Path, res: dict, items: list[Item], probs: np.ndarray,
                       answers: list[str], evidence: list[Evidence] | None, data: Path
                       ) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    out.mkdir(parents=True, exist_ok=True)
    cc = res["cause_confusion"]
    fig, ax = plt.subplots(figsize=(5.5, 4.5))
    cm = np.array(cc["matrix"])
    ax.imshow(cm, cmap="Blues")
    for i in range(cm.shape[0]):
        for j in range(cm.shape[1]):
            ax.text(j, i, cm[i, j], ha="center", va="center", fontsize=8)
    ax.set_xticks(range(len(CAUSES)), CAUSES, rotation=35, ha="right", fontsize=7)
    ax.set_yticks(range(len(CAUSES)), CAUSES, fontsize=7)
    ax.set_xlabel("cause the answer names")
    ax.set_ylabel("logged cause")
    fig.tight_layout()
    fig.savefig(out / "cause_confusion.png", dpi=120)
    plt.close(fig)
    fams = list(res["per_family"])
    fig, ax = plt.subplots(figsize=(7, 3.2))
    x = np.arange(len(fams))
    cols = [("accuracy", "model")] + [(k, k.replace("_", " ")) for k in
                                     ("question_only", "image_only", "majority",
                                      "split_majority")
                                     if k in res["per_family"][fams[0]]]
    for n, (key, label) in enumerate(cols):
        ax.bar(x + n * 0.8 / len(cols), [res["per_family"][f][key] for f in fams],
               width=0.8 / len(cols), label=label)
    ax.set_xticks(x + 0.4 - 0.4 / len(cols), fams, rotation=20, ha="right", fontsize=7)
    ax.set_ylim(0, 1)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "per_family.png", dpi=120)
    plt.close(fig)
    if evidence is not None:
        idx = [i for i, it in enumerate(items) if it.box is not None][:: max(1, sum(
            it.box is not None for it in items) // 6)][:6]
        fig, axes = plt.subplots(2, 3, figsize=(12, 6.4))
        for ax, i in zip(axes.ravel(), idx, strict=False):
            it, ev = items[i], evidence[i]
            ax.imshow(load_rgb(data / it.image))
            x0, y0, x1, y1 = it.box
            ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, color="lime",
                                   lw=1.5))
            b = ev.box
            ax.add_patch(Rectangle((b[0], b[1]), b[2] - b[0], b[3] - b[1], fill=False,
                                   color="red", lw=1.2, ls="--"))
            ax.plot(*ev.point, "r+", ms=10)
            ax.set_title(f"{it.question}\n{answers[int(probs[i].argmax())]}", fontsize=7)
            ax.axis("off")
        for ax in axes.ravel()[len(idx):]:
            ax.axis("off")
        fig.suptitle("green: the object's box; red: the evidence maximum and the box head's "
                     "box", fontsize=8)
        fig.tight_layout()
        fig.savefig(out / "grounding_examples.png", dpi=100)
        plt.close(fig)
    lines = [f"# Scene VQA evaluation: `{res['model']}` model on split `{res['split']}`", "",
             f"Accuracy **{res['accuracy']:.3f}** ({res['correct']}/{res['n']}), 95% CI "
             f"[{res['ci95'][0]:.3f}, {res['ci95'][1]:.3f}] over questions, "
             f"[{res['ci95_segments'][0]:.3f}, {res['ci95_segments'][1]:.3f}] resampling its "
             f"{res['segments']} segments; ECE {res['ece']:.3f}.", "",
             "## Per family (NuScenes-QA layout)", ""]
    head = ["family", "questions", "model"] + [c[1] for c in cols[1:]] + ["ECE"]
    lines += ["| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
    for f in fams:
        r = res["per_family"][f]
        lines.append(f"| {f} | {r['n']} | {r['accuracy']:.3f} | " + " | ".join(
            f"{r[c[0]]:.3f}" for c in cols[1:]) + f" | {r['ece']:.3f} |")
    if "baselines" in res:
        b = res["baselines"]
        lines.append(f"| **all** | {res['n']} | **{res['accuracy']:.3f}** | " + " | ".join(
            f"{b[c[0]]:.3f}" for c in cols[1:]) + f" | {res['ece']:.3f} |")
    if len(res.get("per_town_family", {})) > 1:
        towns = list(res["per_town_family"])
        lines += ["", "## Per town", "", "| family | " + " | ".join(towns) + " |",
                  "|---" * (len(towns) + 1) + "|"]
        for f in fams:
            cells = [res["per_town_family"][t].get(f) for t in towns]
            lines.append(f"| {f} | " + " | ".join(
                f"{c['accuracy']:.3f} ({c['n']})" if c else "-" for c in cells) + " |")
        lines.append("| **all** | " + " | ".join(f"**{res['per_town'][t]:.3f}**"
                                                 for t in towns) + " |")
    rf = res["refusal"]
    lines += ["", "## Refusals", "",
              f"Unanswerable questions refused: {rf['unanswerable_refused']:.3f} "
              f"({rf['unanswerable']}); answerable questions refused: "
              f"{rf['answerable_refused']:.3f} ({rf['answerable']}).", ""]
    if "grounding" in res and res["grounding"].get("questions"):
        g = res["grounding"]
        lines += ["## Grounding", "",
                  f"On {g['questions']} questions about an object with a box: pointing game "
                  f"{g['pointing']:.3f} (15 px tolerance; strict {g['pointing_strict']:.3f}), "
                  f"box IoU at least 0.5: {g['iou_at_least_0.5']:.3f} (mean IoU "
                  f"{g['mean_iou']:.3f}); objectness right on {g['objectness_accuracy']:.3f} "
                  f"of all questions.", "", "| family | questions | pointing | strict | "
                  "IoU>=0.5 |", "|---|---|---|---|---|"]
        for f, r in g["per_family"].items():
            lines.append(f"| {f} | {r['n']} | {r['pointing']:.3f} | "
                         f"{r['pointing_strict']:.3f} | {r['iou_at_least_0.5']:.3f} |")
        lines += ["", "![grounding](grounding_examples.png)", ""]
    if "density" in res:
        d = res["density"]
        lines += ["## Object density", "",
                  f"The density maps' sums against the objects listed for the split's "
                  f"{d['frames']} frames (`objects.json`):", "",
                  "| kind | mean listed | mean abs. error | right, capped at 3 | right |",
                  "|---|---|---|---|---|"]
        for kind, r in d.items():
            if kind != "frames":
                lines.append(f"| {kind} | {r['mean_listed']:.2f} | {r['mae']:.3f} | "
                             f"{r['capped_right']:.3f} | {r['exact_right']:.3f} |")
        lines.append("")
    lines += ["## Figures", "", "![per family](per_family.png)",
              "![cause confusion](cause_confusion.png)", ""]
    (out / "report.md").write_text("\n".join(lines))
    (out / "metrics.json").write_text(json.dumps(res, indent=1))
    write_predictions(out / "predictions.csv", items, probs, answers, evidence)
    return out / "report.md"


PREDICTION_COLUMNS = ("question_id", "image", "family", "question", "answer", "predicted",
                      "confidence", "correct", "cause", "predicted_cause", "actor_id", "box",
                      "point")


def write_predictions(path: Path, items: list[Item], probs: np.ndarray, answers: list[str],
                      evidence: list[Evidence] | None) -> None:
    """One row per question: what was asked, the answer, the model's answer and its
    probability, the causes both name, the object's box and the evidence point (frame
    pixels; empty without a grounding head), for reading the misses one by one."""
    import csv

    top = probs.argmax(1)
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(PREDICTION_COLUMNS)
        for i, it in enumerate(items):
            pred = answers[int(top[i])]
            named = cause_of_answer(pred) if it.family == "cause" else None
            w.writerow([it.question_id, it.image, it.family, it.question, it.answer, pred,
                        f"{float(probs[i, top[i]]):.4f}", int(pred == it.answer), it.cause,
                        named or "", it.actor_id,
                        "" if it.box is None else ",".join(f"{v:.1f}" for v in it.box),
                        "" if evidence is None else
                        ",".join(f"{v:.1f}" for v in evidence[i].point)])
