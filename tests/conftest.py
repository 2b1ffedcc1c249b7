"""Shared fixtures: the towns, and whydrive's own VQA data made at test time: expert drives
recorded in town01 and town02, a neutral-protocol dataset built from them, and a small strong
checkpoint trained on it. Nothing here needs the authors' VQA-AD frames.

Every setting of the drives, the dataset and the model is written out, so that changes to
the library's defaults (the faithful recipe) leave these fixtures as small and fast as they
are (about a minute on two cores).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from whydrive.world.town import Town

OWN_DRIVES = {"town01": {"routes": 5, "seed": 1}, "town02": {"routes": 1, "seed": 1}}
"""Expert routes of 300-700 m at 320x240 and 10 frames/s (about 3,900 frames in all). These
seeds hold every maneuver in both towns: town01's five episodes give both the training
episodes and a held-out one with all five categories; town02's one episode has them all
too, and goes only to the test split."""
OWN_DRIVE = {"driver": "expert", "width": 320, "height": 240, "fps": 10, "appearance": "noon",
             "route_min_m": 300.0, "route_max_m": 700.0}
OWN_DATASET_SIZE = "250"
"""50 frames per category: 40 for training (town01), 5 for testing from each town."""
SMALL_STRONG = {"image_encoder": "efficientnet-lite2", "input_hw": (96, 224), "crop_top": 0.4,
                "use_prev_frame": True, "mirror_augment": True}
"""The strong model on a small input (a 3x7 feature grid: ~15 ms a frame), reading the
previous frame and trained on mirrored frames too (what the mirror test checks)."""
SMALL_TRAINING = {"epochs": 3, "batch_size": 32, "lr": 1e-3, "patience": 2, "members": 1,
                  "val_fraction": 0.2, "min_steps_per_epoch": 20, "image_swap": 0.0,
                  "seed": 0}


@contextmanager
def one_torch_thread() -> Iterator[None]:
    """Torch on one intra-op thread while the block runs. On two cores shared with other
    work, two OpenMP threads wait on each other: features and training took 5-10x longer."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def small_strong():
    """The strong model's ModelConfig at test size (`SMALL_STRONG`)."""
    from whydrive.vqa.recipes import config_for

    return config_for("strong", **SMALL_STRONG)


def small_training(**kw):
    """A TrainConfig at test size (`SMALL_TRAINING`, `kw` on top)."""
    from whydrive.vqa.recipes import TrainConfig

    return TrainConfig(**{**SMALL_TRAINING, **kw})


def own_build_config(**kw):
    """A neutral-protocol BuildConfig of `OWN_DATASET_SIZE` frames, every setting given."""
    from whydrive.dataset.build import BuildConfig

    base = {"protocol": "neutral", "size": OWN_DATASET_SIZE, "seed": 0, "safety_margin_s": 2.0,
            "boundary_margin_s": 0.15, "train_town": "town01", "test_towns": ("town02",),
            "test_episode_fraction": 0.2, "paraphrase": True, "boundary_extra": 0.0,
            "prev_offset_s": 0.3}
    return BuildConfig(**{**base, **kw})


def same(got, want, path="") -> None:
    """`got` (read back from JSON) equals `want`: floats to 1e-9, everything else exactly."""
    if isinstance(want, dict):
        assert isinstance(got, dict) and set(got) == set(want), path
        for k in want:
            same(got[k], want[k], f"{path}.{k}")
    elif isinstance(want, (list, tuple)):
        assert isinstance(got, list) and len(got) == len(want), path
        for i, (g, w) in enumerate(zip(got, want, strict=True)):
            same(g, w, f"{path}[{i}]")
    elif isinstance(want, float) and not isinstance(got, bool):
        assert got == pytest.approx(want, rel=1e-9, abs=1e-12), path
    else:
        assert got == want, path


@pytest.fixture(scope="session")
def town01() -> Town:
    return Town.named("town01")


@pytest.fixture(scope="session")
def town02() -> Town:
    return Town.named("town02")


@pytest.fixture(scope="session")
def own_drives(tmp_path_factory) -> dict[str, Path]:
    """Expert drives recorded now (`OWN_DRIVES`): {town: drive log directory}."""
    from whydrive.drivelog.record import DriveConfig, record_drives

    root = tmp_path_factory.mktemp("own-drives")
    for town, spec in OWN_DRIVES.items():
        record_drives(DriveConfig(town=town, **spec, **OWN_DRIVE), root / town,
                      workers=min(2, spec["routes"]), progress=False)
    return {town: root / town for town in OWN_DRIVES}


@pytest.fixture(scope="session")
def own_dataset(tmp_path_factory, own_drives) -> Path:
    """The neutral-protocol dataset of the drives: train from town01, test from a held-out
    town01 episode and from town02. Treat it as read-only (copy it to write beside it)."""
    from whydrive.dataset.build import build_dataset

    out = tmp_path_factory.mktemp("own-dataset") / "neutral"
    build_dataset([own_drives["town01"], own_drives["town02"]], out, own_build_config())
    return out


@pytest.fixture(scope="session")
def checkpoint(tmp_path_factory, own_dataset) -> Path:
    """A strong checkpoint (one answer head, `SMALL_STRONG`, `SMALL_TRAINING`) trained on
    `own_dataset`'s train split; its directory."""
    from whydrive.vqa.train import train_vqa

    out = tmp_path_factory.mktemp("ck") / "strong"
    with one_torch_thread():
        train_vqa(own_dataset, out, small_strong(), small_training(), progress=False)
    return out


@pytest.fixture(scope="session")
def scene(tmp_path_factory):
    """(drives, dataset, card): expert drives in busy traffic (3 routes in each town,
    5 fps) and the scene-protocol dataset of 400 of their frames. Read-only."""
    from whydrive.dataset.build import BuildConfig, build_dataset
    from whydrive.drivelog.record import DriveConfig, record_drives

    root = tmp_path_factory.mktemp("scene")
    drives = []
    for town, seed in (("town01", 5), ("town02", 6)):
        out = root / f"drive-{town}"
        record_drives(DriveConfig(town=town, driver="expert", routes=3, seed=seed, fps=5,
                                  route_max_m=500.0, traffic="busy"), out,
                      progress=False)
        drives.append(out)
    ds = root / "ds"
    card = build_dataset(drives, ds, BuildConfig(protocol="scene", size="400", seed=1))
    return drives, ds, card


@pytest.fixture(autouse=True, scope="session")
def _forensic_key_outside_home(tmp_path_factory) -> Iterator[None]:
    """Dashboards started by tests sign their logs with a key made for the test session,
    never with (or into) the user's own `~/.config/whydrive` key."""
    import os

    before = os.environ.get("WHYDRIVE_FORENSIC_KEY")
    os.environ["WHYDRIVE_FORENSIC_KEY"] = str(tmp_path_factory.mktemp("key") / "test.key")
    yield
    if before is None:
        os.environ.pop("WHYDRIVE_FORENSIC_KEY", None)
    else:
        os.environ["WHYDRIVE_FORENSIC_KEY"] = before


@pytest.fixture(scope="session")
def scene_model(scene, tmp_path_factory):
    """A grounding strong model (the scene defaults, on a small input) trained on the
    scene dataset's train split. Read-only."""
    from whydrive.vqa.recipes import config_for, train_config_for
    from whydrive.vqa.train import train_vqa

    _, ds, _ = scene
    out = tmp_path_factory.mktemp("scene-model") / "m"
    with one_torch_thread():
        train_vqa(ds, out, config_for("strong", ds, input_hw=(128, 224)),
                  train_config_for("strong", ds, epochs=12, patience=12, lr=2e-3,
                                   batch_size=32), progress=False)
    return out
