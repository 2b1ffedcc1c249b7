"""Shared fixtures: the towns, and a small VQA checkpoint trained on real CARLA frames of
the authors' split (../shared/datasets/vqa-ad, copied at test time, never into the repo)."""

import csv
from pathlib import Path

import pytest

from whydrive.world.town import Town

SHARED = Path(__file__).resolve().parents[2] / "shared" / "datasets" / "vqa-ad"
CSV = SHARED / "VQA annotations" / "Autonomous_Driving_Question_Answering_Annotation_Training.csv"
needs_shared = pytest.mark.skipif(not CSV.exists(), reason="../shared/datasets/vqa-ad absent")


def vqa_ad_subset(root: Path, protocols: tuple[str, ...]) -> Path:
    """Frames 1-4 of two segments per category (40 rows), imported once per protocol into
    `root/<protocol>` as split `train`."""
    from whydrive.dataset.vqa_ad import import_vqa_ad

    rows = list(csv.DictReader(CSV.open(encoding="utf-8-sig")))
    keep = [r for r in rows if any(f"seg{s}_frame{f}." in r["Path"]
                                   for s in (1, 2) for f in range(1, 5))]
    sub = root / "sub.csv"
    with sub.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(keep)
    for protocol in protocols:
        import_vqa_ad(sub, SHARED / "Training Data", root / protocol, protocol=protocol,
                      split="train")
    return root


@pytest.fixture(scope="session")
def town01() -> Town:
    return Town.named("town01")


@pytest.fixture(scope="session")
def town02() -> Town:
    return Town.named("town02")


@pytest.fixture(scope="session")
def checkpoint(tmp_path_factory) -> Path:
    """A strong checkpoint trained for 1 epoch on the 40-row subset (neutral protocol)."""
    if not CSV.exists():
        pytest.skip("../shared/datasets/vqa-ad absent")
    from whydrive.vqa.train import TrainConfig, config_for, train_vqa

    root = vqa_ad_subset(tmp_path_factory.mktemp("ck"), ("neutral",))
    train_vqa(root / "neutral", root / "m", config_for("strong"), TrainConfig(epochs=1),
              progress=False)
    return root / "m"
