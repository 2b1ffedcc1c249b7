"""Which answers a question can take: those of its family, the family read from the question.

Each family of the scene protocol has its own answers: yes or no for `exist`, the five cause
sentences for `cause` and `premise`, the action sentences for `action`, and so on. The
answer head scores all of them for every question, so a phrasing it never saw can land on
another family's answer: the passenger's "Why is the car stopping?" (held out from
training, `dataset.scene.T`) answered with "The car is standing still ...", which names no
cause at all. What a question asks for is a property of its words, the way VQA models read
an answer type from the question; which answer of that type is the image's part.

So the question's family is read from its sentence embedding (MiniLM, normalised): its
largest cosine similarity `s_f` to each family's training questions, and the family's
weight `w_f = softmax(s / tau)`. The answer probabilities become
`p(a) * m(a) / sum_b p(b) m(b)`, with `m(a)` the summed weight of the families that hold
`a`. A question between families keeps both families' answers in proportion; a question
clearly of one family keeps only its answers, in the proportions the image gave them.

Calibration: the temperature `tau` is fitted (maximum likelihood of the true family over
the distinct training questions) on similarities a fresh phrasing would reach: each
question's own kind is left out where its family has other kinds of question (all
phrasings of "is there a pedestrian?" together, as `vqa.refusal` is calibrated), its own
phrasing only where the kind is its family's only one (`status`, `action`), since leaving
that kind out would leave the family nothing to be near.

The far-question refusal (`vqa.refusal`) is applied after this: a question far from every
template is still refused, whatever family it is nearest. A training phrasing is already
answered within its family, so the test split scores the same with answer types or
without; held-out phrasings gain (`runs/s25/v3` on the paraphrase split of `runs/scene-ds9`:
cause 0.702 to 0.747, action 0.410 to 0.475, premise 0.735 to 0.747, exist unchanged).
MiniLM reads a family only roughly (left out as above, 59% of the distinct training
questions are nearest their own family; "Why is the car stopping?" is about as near the
action questions as the cause ones), so the weights stay soft.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from whydrive.vqa.data import Item

_TAUS = np.geomspace(1e-3, 1.0, 61)


@dataclass(frozen=True)
class AnswerTypes:
    families: tuple[str, ...]
    questions: tuple[str, ...]
    """The distinct training questions."""
    embeddings: np.ndarray
    """Their sentence embeddings (N, 384), normalised."""
    family_of: np.ndarray
    """(N,) each question's index in `families`."""
    allowed: np.ndarray
    """(families, answers) bool: the answers each family's training questions had."""
    tau: float
    calibration: dict

    def family_similarity(self, qvec: torch.Tensor | np.ndarray) -> np.ndarray:
        """(n, families): each question's largest similarity to each family's questions."""
        q = np.asarray(qvec, dtype=np.float32)
        sim = q @ self.embeddings.T
        out = np.full((len(q), len(self.families)), -1.0, dtype=np.float32)
        for f in range(len(self.families)):
            cols = self.family_of == f
            if cols.any():
                out[:, f] = sim[:, cols].max(axis=1)
        return out

    def family_weights(self, qvec: torch.Tensor | np.ndarray) -> np.ndarray:
        """(n, families): P(family | question), rows summing to 1."""
        return _softmax(self.family_similarity(qvec), self.tau)

    def family(self, question_vecs: torch.Tensor | np.ndarray) -> list[str]:
        """The most likely family of each question."""
        return [self.families[i] for i in self.family_weights(question_vecs).argmax(1)]

    def apply(self, probs: np.ndarray, qvec: torch.Tensor | np.ndarray) -> np.ndarray:
        """Answer probabilities (N, answers) restricted to the question's families'."""
        m = self.family_weights(qvec) @ self.allowed.astype(np.float32)
        out = probs * m
        return out / np.maximum(out.sum(axis=1, keepdims=True), 1e-30)

    def to_dict(self) -> dict:
        return {"families": list(self.families), "questions": list(self.questions),
                "embeddings": torch.from_numpy(self.embeddings.astype(np.float16)),
                "family_of": self.family_of.astype(int).tolist(),
                "allowed": [np.flatnonzero(r).tolist() for r in self.allowed],
                "n_answers": int(self.allowed.shape[1]), "tau": self.tau,
                "calibration": self.calibration}

    @classmethod
    def from_dict(cls, d: dict) -> AnswerTypes:
        emb = d["embeddings"]
        emb = emb.float().numpy() if isinstance(emb, torch.Tensor) else np.asarray(emb)
        allowed = np.zeros((len(d["families"]), int(d["n_answers"])), dtype=bool)
        for f, idx in enumerate(d["allowed"]):
            allowed[f, idx] = True
        return cls(tuple(d["families"]), tuple(d["questions"]), emb.astype(np.float32),
                   np.asarray(d["family_of"], dtype=np.int64), allowed, float(d["tau"]),
                   dict(d.get("calibration", {})))


def _softmax(s: np.ndarray, tau: float) -> np.ndarray:
    z = (s - s.max(axis=1, keepdims=True)) / tau
    e = np.exp(z)
    return e / e.sum(axis=1, keepdims=True)


def fit_answer_types(questions: list[str], kinds: list[str], families: list[str],
                     answers_given: list[str], embed, answers: list[str]
                     ) -> AnswerTypes | None:
    """From the training questions (each with its kind, its family and its answer);
    `embed`: questions -> normalised embeddings; `answers`: the model's answers in order.
    None when the data has fewer than two families (nothing to choose between)."""
    fams = sorted(set(families))
    if len(fams) < 2:
        return None
    fi = {f: i for i, f in enumerate(fams)}
    ai = {a: i for i, a in enumerate(answers)}
    allowed = np.zeros((len(fams), len(answers)), dtype=bool)
    seen: dict[str, tuple[str, str]] = {}
    for q, k, f, a in zip(questions, kinds, families, answers_given, strict=True):
        if a not in ai:
            raise ValueError(f"answer {a!r} of question {q!r} is not among the model's "
                             f"answers; expected the dataset the model was trained on")
        allowed[fi[f], ai[a]] = True
        prev = seen.setdefault(q, (k, f))
        if prev[1] != f:
            raise ValueError(f"question {q!r} is in families {prev[1]!r} and {f!r}; expected "
                             f"each question text in one family")
    qs = sorted(seen)
    emb = np.asarray(embed(qs), dtype=np.float32)
    kind = np.array([seen[q][0] for q in qs])
    fam = np.array([fi[seen[q][1]] for q in qs])
    kinds_of = {f: set(kind[fam == f]) for f in range(len(fams))}
    sim = emb @ emb.T
    s = np.full((len(qs), len(fams)), -1.0)
    for i in range(len(qs)):
        keep = kind != kind[i] if len(kinds_of[fam[i]]) > 1 else np.arange(len(qs)) != i
        for f in range(len(fams)):
            cols = keep & (fam == f)
            if cols.any():
                s[i, f] = sim[i, cols].max()
    nll = [-np.log(_softmax(s, t)[np.arange(len(qs)), fam] + 1e-12).mean() for t in _TAUS]
    tau = float(_TAUS[int(np.argmin(nll))])
    w = _softmax(s, tau)
    top = w.argmax(1) == fam
    cal = {"questions": len(qs), "tau": tau, "nll": float(min(nll)),
           "left_out_family_accuracy": float(top.mean()),
           "left_out_true_family_weight_min": float(w[np.arange(len(qs)), fam].min()),
           "misread": sorted(q for q, ok in zip(qs, top, strict=True) if not ok)}
    return AnswerTypes(tuple(fams), tuple(qs), emb, fam, allowed, tau, cal)


def training_answer_types(items: list[Item], answers: list[str], sentences) -> dict | None:
    """`fit_answer_types` as a checkpoint stores it, from a scene dataset's training items;
    None for a dataset without families or a model without sentence embeddings."""
    from whydrive.dataset.scene import template_key

    if sentences is None or not any(i.family for i in items):
        return None
    model = fit_answer_types([i.question for i in items],
                             [template_key(i.question) or i.question for i in items],
                             [i.family for i in items], [i.answer for i in items],
                             lambda qs: sentences(qs).numpy(), answers)
    return None if model is None else model.to_dict()


def refit_answer_types(model_dir: str | Path, data: str | Path | None = None) -> dict:
    """Fit (or re-fit) a trained scene model's answer types from its training questions
    (`data`, default the dataset it was trained on), keeping everything else: a model
    trained before answer types existed gains them without retraining. Rewrites the
    checkpoint in place; returns the old and new calibration."""
    from whydrive.vqa.refusal import refit_from_training_questions

    return refit_from_training_questions(model_dir, data, "answer_types",
                                         training_answer_types,
                                         "answer types compare the question's sentence "
                                         "embedding",
                                         "has no scene families")
