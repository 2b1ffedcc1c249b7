"""The on-disk layout of a dataset, shared by `dataset build` and `dataset import-vqa-ad`.

    meta/info.json                 format version, protocol, config, seed, sources
    images/<town>/<name>.jpg       the frames (hard links to the drive's files when possible)
    <split>.csv                    VQA-AD layout: Question_ID, Question, Type, Answer, Path
                                   (relative to the dataset), plus Category, Town, Segment
    vqa/<split>_questions.json     VQA v2-style questions
    vqa/<split>_annotations.json   VQA v2-style annotations
    answers.json                   the answer list (model classes), in a fixed order
    vocab.json                     question vocabulary (lower-cased tokens, punctuation split)
    card.json, card.md, examples.png   counts per category, split and town; example frames

JSON is written with sorted keys and no timestamps, so the same inputs give the same bytes.
"""

from __future__ import annotations

import csv
import json
import os
import re
import shutil
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

from whydrive.dataset.protocols import QA
from whydrive.drivelog.reader import read_json
from whydrive.world.maneuver import MANEUVERS

DATASET_FORMAT = "whydrive.dataset"
DATASET_VERSION = 1
CSV_COLUMNS = ("Question_ID", "Question", "Type", "Answer", "Path", "Category", "Town",
               "Segment", "PremiseTrue", "PrevPath")
SCENE_COLUMNS = ("Family", "Cause", "Actor_ID", "Box")
"""Extra CSV columns of the scene protocol: the question's family, the cause the frame's
drive logged, the actor the answer is about (empty when none) and its box in the image
(x0,y0,x1,y1 in pixels, empty when none)."""
TOKEN = re.compile(r"[a-z0-9]+(?:-[a-z0-9]+)*|[^\sa-z0-9]")


def tokenize(text: str) -> list[str]:
    """Lower-cased words with punctuation split off ("left?" -> "left", "?")."""
    return TOKEN.findall(text.lower())


@dataclass(frozen=True)
class Sample:
    """One frame of a dataset, before its questions are asked."""

    split: str
    source: Path
    image: str
    """Path relative to the dataset root."""
    town: str
    category: str
    segment: str
    key: int
    """Picks the question templates (spread evenly over the dataset)."""
    prev_source: Path | None = None
    prev_image: str | None = None
    """The frame a tenth of a second earlier (30 frames/s: 3 frames), for motion."""


SPLIT_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")
"""A split is a file `<split>.csv` at the dataset's root: a plain name, no path."""
NEEDED_COLUMNS = ("Question_ID", "Question", "Type", "Answer", "Path", "Category", "Town",
                  "Segment")
"""The columns a split's CSV must have (PremiseTrue and PrevPath are optional)."""
EXPECTED = "expected a dataset directory written by `whydrive dataset build` or `import-vqa-ad`"


def check_split_name(split: str) -> None:
    """Refuse a split name that is not a plain file name (it names `<split>.csv`)."""
    if not SPLIT_NAME.fullmatch(split):
        raise ValueError(f"split is {split!r}, expected a plain name such as train or test "
                         f"(letters, digits, '_', '-', '.')")


def read_dataset_info(root: str | Path) -> dict:
    """`meta/info.json` of a dataset, checked: the directory exists, is a dataset of this
    format version and has its answer list. A hand-made dataset without meta/info.json (a
    split CSV and answers.json only) gives {}."""
    root = Path(root)
    if not root.exists():
        raise ValueError(f"{root}: no such directory; {EXPECTED}")
    if not root.is_dir():
        raise ValueError(f"{root}: is a file, not a dataset; {EXPECTED}")
    path = root / "meta" / "info.json"
    info: dict = {}
    if path.is_file():
        info = read_json(path, "a dataset's info")
        if not isinstance(info, dict):
            raise ValueError(f"{path}: holds a JSON {type(info).__name__}, expected an object "
                             f"(a dataset's info)")
        if info.get("format") != DATASET_FORMAT:
            hint = ("; it is a drive log: make a dataset of it with `whydrive dataset build`"
                    if info.get("format") == "whydrive.drivelog" else "")
            raise ValueError(f"{path}: field 'format' is {info.get('format')!r}, expected "
                             f"{DATASET_FORMAT!r}{hint}")
        if info.get("version") != DATASET_VERSION:
            raise ValueError(f"{path}: unknown version {info.get('version')!r}, this whydrive "
                             f"reads version {DATASET_VERSION}")
    elif not any(root.glob("*.csv")):
        raise ValueError(f"{root}: not a dataset (no meta/info.json and no split CSV); "
                         f"{EXPECTED}")
    answers_path = root / "answers.json"
    if not answers_path.is_file():
        raise ValueError(f"{root}: not a dataset (no answers.json); {EXPECTED}")
    answers = read_json(answers_path, "the dataset's answer list")
    if not (isinstance(answers, list) and answers and all(isinstance(a, str) for a in answers)):
        raise ValueError(f"{answers_path}: expected a non-empty JSON list of answer strings")
    return info


def read_split_rows(root: str | Path, split: str) -> list[dict[str, str]]:
    """The rows of a dataset split, checked: the dataset (`read_dataset_info`), the split's
    CSV, its columns, and at least one row."""
    root = Path(root)
    check_split_name(split)
    read_dataset_info(root)
    path = root / f"{split}.csv"
    if not path.is_file():
        have = sorted(p.stem for p in root.glob("*.csv"))
        raise ValueError(f"{root}: no split {split!r} (have {', '.join(have) or 'none'})")
    try:
        with path.open(newline="", encoding="utf-8") as f:
            reader = csv.DictReader(f)
            header = list(reader.fieldnames or [])
            missing = [c for c in NEEDED_COLUMNS if c not in header]
            if missing:
                raise ValueError(f"{path}: missing column {missing[0]!r}, expected "
                                 f"{', '.join(NEEDED_COLUMNS)}")
            rows = list(reader)
    except (UnicodeDecodeError, csv.Error) as e:
        raise ValueError(f"{path}: not a readable CSV ({e}); {EXPECTED}") from None
    if not rows:
        raise ValueError(f"{path}: no rows; expected at least one question in split {split!r}")
    for n, r in enumerate(rows, 2):
        if not str(r.get("Question_ID") or "").strip().lstrip("-").isdigit():
            raise ValueError(f"{path}:{n}: Question_ID is {r.get('Question_ID')!r}, expected "
                             f"an integer")
    return rows


DECODED_JPEG_QUALITY = 95
"""Frames a drive keeps only in its video are decoded and written as JPEG at this quality
(the drives' own JPEG frames are linked as they are, at the recorder's 90)."""


def _place_images(pairs: list[tuple[Path, Path]]) -> None:
    """Put each source frame at its dataset path: a drive's JPEG is hard-linked (copied
    across file systems), a frame of a drive's video is decoded and written as JPEG. Videos
    are read in order, each once."""
    from PIL import Image

    from whydrive.drivelog.frames import FrameReader, parse_ref, sort_key

    todo = {dst: src for src, dst in pairs if not dst.exists()}
    with FrameReader() as reader:
        for dst, src in sorted(todo.items(), key=lambda kv: sort_key(kv[1])):
            dst.parent.mkdir(parents=True, exist_ok=True)
            if parse_ref(src) is not None:
                tmp = dst.with_name(dst.name + ".tmp")
                Image.fromarray(reader.read(src)).save(tmp, format="JPEG",
                                                       quality=DECODED_JPEG_QUALITY)
                os.replace(tmp, dst)
                continue
            try:
                os.link(src, dst)
            except OSError:
                shutil.copyfile(src, dst)


def _dump(path: Path, data) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=1, sort_keys=True, ensure_ascii=False) + "\n")
    os.replace(tmp, path)


def write_dataset(root: Path, samples: list[tuple[Sample, list[QA]]], info: dict,
                  answers: list[str]) -> dict:
    """Write images, CSVs, VQA v2 JSON, answer list, vocabulary and the card."""
    root.mkdir(parents=True, exist_ok=True)
    by_split: dict[str, list[tuple[Sample, list[QA]]]] = {}
    for s, qas in samples:
        by_split.setdefault(s.split, []).append((s, qas))
    answer_set = list(answers)
    for _, qas in samples:
        for qa in qas:
            if qa.answer not in answer_set:
                answer_set.append(qa.answer)
    scene = any(hasattr(qa, "family") for _, qas in samples for qa in qas)
    columns = CSV_COLUMNS + (SCENE_COLUMNS if scene else ())
    vocab: Counter = Counter()
    qid = 0
    image_ids: dict[str, int] = {}
    counts: dict = {}
    pairs = [(s.source, root / s.image) for s, _ in samples]
    pairs += [(s.prev_source, root / s.prev_image) for s, _ in samples
              if s.prev_source is not None and s.prev_image is not None]
    _place_images(pairs)
    for split in sorted(by_split):
        rows, questions, annotations = [], [], []
        for s, qas in by_split[split]:
            image_id = image_ids.setdefault(s.image, len(image_ids))
            c = counts.setdefault(split, {}).setdefault(s.town, {m.value: 0 for m in MANEUVERS})
            c[s.category] = c.get(s.category, 0) + 1
            for qa in qas:
                qid += 1
                vocab.update(tokenize(qa.question))
                row = {"Question_ID": qid, "Question": qa.question, "Type": qa.qtype,
                       "Answer": qa.answer, "Path": s.image, "Category": s.category,
                       "Town": s.town, "Segment": s.segment,
                       "PremiseTrue": int(qa.premise_true), "PrevPath": s.prev_image or ""}
                if scene:
                    box = getattr(qa, "box", None)
                    aid = getattr(qa, "actor_id", -1)
                    row.update({"Family": qa.family, "Cause": qa.cause,
                                "Actor_ID": "" if aid < 0 else aid,
                                "Box": "" if box is None else
                                ",".join(f"{v:.1f}" for v in box)})
                rows.append(row)
                questions.append({"image_id": image_id, "question": qa.question,
                                  "question_id": qid, "image": s.image})
                annotations.append({
                    "question_id": qid, "image_id": image_id, "question_type": qa.qtype,
                    "answer_type": "other", "multiple_choice_answer": qa.answer,
                    "answers": [{"answer": qa.answer, "answer_confidence": "yes",
                                 "answer_id": 1}],
                    "category": s.category, "town": s.town, "segment": s.segment})
        tmp = root / f"{split}.csv.tmp"
        with tmp.open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=columns)
            w.writeheader()
            w.writerows(rows)
        os.replace(tmp, root / f"{split}.csv")
        header = {"info": {"description": "whydrive VQA about the car's actions",
                           "version": DATASET_VERSION}, "data_subtype": split,
                  "task_type": "Open-Ended", "data_type": "whydrive"}
        _dump(root / "vqa" / f"{split}_questions.json", {**header, "questions": questions})
        _dump(root / "vqa" / f"{split}_annotations.json", {**header,
                                                            "annotations": annotations})
    _dump(root / "answers.json", answer_set)
    _dump(root / "vocab.json", sorted(vocab))
    card = {"counts": counts, "frames": len(samples),
            "questions": qid, "answers": len(answer_set)}
    if "families" in info:
        card["families"] = info["families"]
    _dump(root / "card.json", card)
    _dump(root / "meta" / "info.json", {"format": DATASET_FORMAT, "version": DATASET_VERSION,
                                        **info})
    _write_card(root, card, info, by_split)
    return card


def _write_card(root: Path, card: dict, info: dict, by_split) -> None:
    lines = [f"# Dataset card: {root.name}", "",
             f"Protocol `{info.get('protocol')}`, seed {info.get('seed')}, "
             f"{card['frames']} frames, {card['questions']} questions, "
             f"{card['answers']} answers.", "",
             "| split | town | " + " | ".join(m.value for m in MANEUVERS) + " |",
             "|---|---|" + "---|" * len(MANEUVERS)]
    for split, towns in sorted(card["counts"].items()):
        for town, c in sorted(towns.items()):
            lines.append(f"| {split} | {town} | "
                         + " | ".join(str(c.get(m.value, 0)) for m in MANEUVERS) + " |")
    if "families" in card:
        lines += ["", "Answers per family and split (balanced as the drives allow):", "",
                  "| split | family | questions | answers | entropy (bits) | max | majority "
                  "share | 1/k | question-only ceiling |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for split, fams in sorted(card["families"].items()):
            for fam, st in fams.items():
                if st.get("questions"):
                    lines.append(f"| {split} | {fam} | {st['questions']} | {st['answers']} | "
                                 f"{st['entropy_bits']} | {st['max_entropy_bits']} | "
                                 f"{st['majority_share']} | {st['uniform_share']} | "
                                 f"{st.get('question_only_ceiling', '')} |")
        lines += ["", "The question-only ceiling is the most a model reading only the question "
                  "could answer right (each distinct question with its most common answer)."]
    lines += ["", "![examples](examples.png)", ""]
    (root / "card.md").write_text("\n".join(lines))
    _examples_png(root, by_split)


def _examples_png(root: Path, by_split) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from PIL import Image

    per_cat: dict[str, list] = {m.value: [] for m in MANEUVERS}
    for split in sorted(by_split):
        for s, _ in by_split[split]:
            if len(per_cat.get(s.category, [])) < 4:
                per_cat.setdefault(s.category, []).append(s)
    cols = 4
    fig, axes = plt.subplots(len(MANEUVERS), cols, figsize=(cols * 2.4, len(MANEUVERS) * 1.9))
    for r, m in enumerate(MANEUVERS):
        for c in range(cols):
            ax = axes[r][c]
            ax.axis("off")
            items = per_cat[m.value]
            if c < len(items):
                img = Image.open(root / items[c].image)
                img.thumbnail((320, 240))
                ax.imshow(img)
                ax.set_title(f"{items[c].town} {items[c].split}", fontsize=6)
            if c == 0:
                ax.text(-0.05, 0.5, m.value.replace("_", " "), transform=ax.transAxes,
                        fontsize=7, ha="right", va="center")
    fig.tight_layout()
    fig.savefig(root / "examples.png", dpi=110)
    plt.close(fig)
