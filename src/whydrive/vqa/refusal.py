"""Refusing questions far from everything the explainer was trained to answer.

The answer head learns to refuse the unanswerable questions it was shown; a question unlike
any training question ("what's the weather on Mars?") may still land on some answer with
confidence. So the question's sentence embedding (MiniLM, normalised) is compared with
those of the answerable training questions: its largest cosine similarity `s` says how
far it is from every template.

Calibration: a fresh phrasing of an answerable question must stay answerable, so the
similarities a new phrasing reaches are estimated leaving each *kind* of question out: every
answerable training question's largest similarity to the questions of other kinds (for the
scene protocol, other keys of `dataset.scene.T`: all phrasings of "what is the car doing?"
are left out together). Leaving out only the phrasing itself kept its sibling phrasings,
which say the same thing in nearly the same words, so it set the threshold where the
passenger's own words already fall: the committed scene explainer refused 0.040 of the
held-out paraphrase split's answerable questions that way, and "Tell me what the ego
vehicle is doing." 83% of the time (README). The unanswerable training questions give the
other side. A logistic curve `p_far(s) = sigmoid(a * (s0 - s))` is fitted to both (classes
weighted equally, an L2 pull on `a`), and at answer time the refusal's probability becomes
`p_refuse + (1 - p_refuse) * p_far`, the other answers scaled by `1 - p_far`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from whydrive.config import from_dict
from whydrive.vqa.checkpoint import CHECKPOINT_FILE, load_checkpoint
from whydrive.vqa.data import Item, read_split
from whydrive.vqa.encoders import SentenceEmbeddings
from whydrive.vqa.models import ModelConfig
from whydrive.vqa.recipes import TrainConfig

REFUSAL = "I can't tell that from what the car sees."


@dataclass(frozen=True)
class RefusalModel:
    questions: tuple[str, ...]
    """The answerable training questions (distinct)."""
    embeddings: np.ndarray
    """Their sentence embeddings (N, 384), normalised."""
    a: float
    s0: float
    answer_index: int
    """The refusal's index among the model's answers."""
    calibration: dict

    def similarity(self, qvec: torch.Tensor | np.ndarray) -> np.ndarray:
        q = np.asarray(qvec, dtype=np.float32)
        return (q @ self.embeddings.T).max(axis=1)

    def p_far(self, qvec: torch.Tensor | np.ndarray) -> np.ndarray:
        return 1.0 / (1.0 + np.exp(-self.a * (self.s0 - self.similarity(qvec))))

    def apply(self, probs: np.ndarray, qvec: torch.Tensor | np.ndarray) -> np.ndarray:
        """Calibrated answer probabilities (N, answers) with the far questions' refusal."""
        far = self.p_far(qvec)[:, None]
        out = probs * (1.0 - far)
        out[:, self.answer_index] += far[:, 0]
        return out

    def to_dict(self) -> dict:
        return {"questions": list(self.questions),
                "embeddings": torch.from_numpy(self.embeddings.astype(np.float16)),
                "a": self.a, "s0": self.s0, "answer_index": self.answer_index,
                "calibration": self.calibration}

    @classmethod
    def from_dict(cls, d: dict) -> RefusalModel:
        emb = d["embeddings"]
        emb = emb.float().numpy() if isinstance(emb, torch.Tensor) else np.asarray(emb)
        return cls(tuple(d["questions"]), emb.astype(np.float32), float(d["a"]),
                   float(d["s0"]), int(d["answer_index"]), dict(d.get("calibration", {})))


def _logistic(s: np.ndarray, y: np.ndarray, l2: float = 1e-5, steps: int = 200
              ) -> tuple[float, float]:
    """Fit p(y=1 | s) = sigmoid(w * s + b), classes weighted equally; returns (a, s0) with
    w = -a, b = a * s0."""
    x = np.stack([s, np.ones_like(s)], axis=1)
    wts = np.where(y == 1, 0.5 / max(y.sum(), 1), 0.5 / max((1 - y).sum(), 1))
    theta = np.zeros(2)
    for _ in range(steps):  # Newton's method on the weighted, L2-pulled log loss
        p = 1.0 / (1.0 + np.exp(-(x @ theta)))
        g = x.T @ (wts * (p - y)) + l2 * np.array([theta[0], 0.0])
        h = (x * (wts * p * (1 - p))[:, None]).T @ x + l2 * np.diag([1.0, 0.0]) + 1e-9
        step = np.linalg.solve(h, g)
        theta -= step
        if np.abs(step).max() < 1e-8:
            break
    a = -theta[0]
    return float(a), float(theta[1] / a) if a else 0.0


def fit_refusal(questions: list[str], kinds: list[str], answerable: list[bool],
                embed, answers: list[str]) -> RefusalModel | None:
    """From the training questions (each with its kind, the unit left out in calibration,
    and whether it is answerable); `embed`: questions -> normalised embeddings. None when the
    data has no refusal answer or no unanswerable question to calibrate against."""
    if REFUSAL not in answers or all(answerable) or not any(answerable):
        return None
    seen: dict[str, tuple[str, bool]] = {}
    for q, t, ok in zip(questions, kinds, answerable, strict=True):
        seen.setdefault(q, (t, ok))
    qs = sorted(seen)
    emb = np.asarray(embed(qs), dtype=np.float32)
    kind = np.array([seen[q][0] for q in qs])
    ok = np.array([seen[q][1] for q in qs])
    sim = emb @ emb[ok].T
    loo = np.array([sim[i][kind[ok] != kind[i]].max() if (kind[ok] != kind[i]).any()
                    else 1.0 for i in range(len(qs))])
    # Answerable: their nearest question of another kind; unanswerable: the nearest
    # answerable one.
    s = np.where(ok, loo, sim.max(axis=1))
    a, s0 = _logistic(s.astype(np.float64), (~ok).astype(np.float64))
    cal = {"answerable_questions": int(ok.sum()), "unanswerable_questions": int((~ok).sum()),
           "answerable_similarity_min": float(s[ok].min()),
           "answerable_similarity_p05": float(np.quantile(s[ok], 0.05)),
           "unanswerable_similarity_max": float(s[~ok].max()),
           "threshold": s0, "slope": a}
    return RefusalModel(tuple(np.array(qs)[ok].tolist()), emb[ok], a, s0,
                        answers.index(REFUSAL), cal)


def training_refusal(items: list[Item], answers: list[str],
                     sentences: SentenceEmbeddings | None) -> dict | None:
    """The far-question refusal (`fit_refusal`) as a checkpoint stores it, calibrated on the
    training questions of a dataset with an unanswerable family; None otherwise."""
    from whydrive.dataset.scene import template_key

    if sentences is None or not any(i.family for i in items):
        return None
    model = fit_refusal([i.question for i in items],
                        [template_key(i.question) or i.question for i in items],
                        [i.family != "unanswerable" for i in items],
                        lambda qs: sentences(qs).numpy(), answers)
    return None if model is None else model.to_dict()


def refit_refusal(model_dir: str | Path, data: str | Path | None = None) -> dict:
    """Re-fit a trained scene model's far-question refusal from its training questions
    (`data`, default the dataset it was trained on), keeping everything else: after a change
    to the calibration, without retraining. Rewrites the checkpoint in place; returns the
    old and new calibration."""
    return refit_from_training_questions(
        model_dir, data, "refusal", training_refusal,
        "the refusal compares the question's sentence embedding",
        "has no scene family or no unanswerable question")


def refit_from_training_questions(model_dir: str | Path, data: str | Path | None, field: str,
                                  fit, why: str, empty: str) -> dict:
    """Re-fit one question-side part of a trained strong model, checkpoint field `field`,
    with `fit(items, answers, sentences) -> dict | None` on its training split (`data`,
    default the dataset it was trained on), keeping everything else; the refusal and the
    answer types (`vqa.answer_types`) both re-fit this way. Rewrites the checkpoint in
    place; returns the old and new calibration. `why` (a strong model is needed) and `empty`
    (what the split lacks when `fit` gives None) word the errors."""
    _, ckpt = load_checkpoint(model_dir)
    file = Path(model_dir) / CHECKPOINT_FILE if Path(model_dir).is_dir() else Path(model_dir)
    kind = from_dict(ModelConfig, ckpt["model_config"]).kind
    if kind != "strong":
        raise ValueError(f"{file}: model_config.kind is {kind!r}; expected a strong model "
                         f"({why})")
    for name in ("train_config", "dataset"):
        if not ckpt.get(name):
            raise ValueError(f"{file}: field {name!r} is missing; expected a checkpoint "
                             f"written by `whydrive vqa train`")
    data = Path(data or ckpt["dataset"])
    tcfg = from_dict(TrainConfig, ckpt["train_config"])
    try:
        items = read_split(data, tcfg.split)
    except ValueError as e:
        raise ValueError(f"{e}; expected the scene dataset {file} was trained on") from None
    new = fit(items, ckpt["answers"], SentenceEmbeddings())
    if new is None:
        raise ValueError(f"{data}: split {tcfg.split!r} {empty}; expected the scene dataset "
                         f"{file} was trained on")
    old = (ckpt.get(field) or {}).get("calibration")
    ckpt[field] = new
    tmp = file.with_name(file.name + ".tmp")
    torch.save(ckpt, tmp)
    os.replace(tmp, file)
    return {"old": old, "new": new["calibration"]}
