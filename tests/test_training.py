"""Training reproduces from its seed, stores float16 weights that are exactly the evaluated
ones, and the defaults are the faithful recipe."""

from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from whydrive.dataset.build import BuildConfig
from whydrive.dataset.layout import Sample, write_dataset
from whydrive.dataset.protocols import all_answers, questions_for
from whydrive.world.maneuver import MANEUVERS


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory, town01) -> Path:
    """Rendered town01 frames (96x128), four segments per category, neutral questions."""
    from whydrive.sensors.camera import render_route_frame

    root = tmp_path_factory.mktemp("tiny")
    src = root / "src"
    src.mkdir()
    samples, key = [], 0
    for c, m in enumerate(MANEUVERS):
        for s in range(4):
            for f in range(2):
                img = render_route_frame(town01, seed=10 * c + s, at_m=20.0 + 7.0 * f,
                                         width=128, height=96)
                path = src / f"c{c}_s{s}_f{f}.jpg"
                Image.fromarray(img).save(path)
                sample = Sample("train", path, f"images/town01/{path.name}", "town01",
                                m.value, f"town01-c{c}-s{s}", key, path,
                                f"images/town01/{path.name}")
                samples.append((sample, questions_for("neutral", m, key)))
                key += 1
    write_dataset(root / "ds", samples, {"protocol": "neutral", "seed": 0, "size": "tiny",
                                         "prev_offset_s": 0.3}, all_answers("neutral"))
    return root / "ds"


def _train(data: Path, seed: int) -> dict:
    from whydrive.vqa.recipes import TrainConfig, config_for
    from whydrive.vqa.train import train_vqa

    return train_vqa(data, "", config_for("strong", input_hw=(64, 96)),
                     TrainConfig(epochs=2, members=2, seed=seed, patience=5), progress=False,
                     save=False)


def test_same_seed_gives_the_same_weights_bit_for_bit(tiny_dataset):
    threads = torch.get_num_threads()
    a, b, other = _train(tiny_dataset, 0), _train(tiny_dataset, 0), _train(tiny_dataset, 1)
    assert a["state_dict"].keys() == b["state_dict"].keys()
    for k in a["state_dict"]:
        assert torch.equal(a["state_dict"][k], b["state_dict"][k]), k
    assert a["temperature"] == b["temperature"]
    assert any(not torch.equal(a["state_dict"][k], other["state_dict"][k])
               for k in a["state_dict"] if a["state_dict"][k].is_floating_point())
    # Heads learn on one thread; the caller's thread count is restored.
    assert torch.get_num_threads() == threads


def test_weights_are_stored_in_float16_and_load_as_the_evaluated_model(tiny_dataset, tmp_path):
    from whydrive.vqa.checkpoint import load_checkpoint
    from whydrive.vqa.recipes import TrainConfig, config_for
    from whydrive.vqa.train import train_vqa

    ckpt = train_vqa(tiny_dataset, tmp_path / "m", config_for("strong", input_hw=(64, 96)),
                     TrainConfig(epochs=1, members=1), progress=False)
    floats = [v for v in ckpt["state_dict"].values() if v.is_floating_point()]
    assert floats and all(v.dtype == torch.float16 for v in floats)
    assert ckpt["weights_dtype"] == "float16"
    model, _ = load_checkpoint(tmp_path / "m")
    for name, p in model.state_dict().items():
        assert p.dtype == torch.float32
        assert torch.equal(p, ckpt["state_dict"][name].float()), name


def test_defaults_are_the_faithful_recipe():
    from whydrive.vqa.recipes import TrainConfig, config_for, train_config_for

    assert BuildConfig().prev_offset_s == 0.3 and BuildConfig().boundary_extra == 0.4
    strong = config_for("strong")
    assert strong.crop_top == 0.4 and tuple(strong.input_hw) == (192, 448)
    assert strong.image_encoder == "efficientnet-lite0"
    assert strong.use_prev_frame and strong.mirror_augment
    t = train_config_for("strong")
    assert (t.lr, t.patience, t.members) == (3e-4, 2, 3)
    assert train_config_for("paper") == TrainConfig()
    assert config_for("paper").crop_top == 0.0
    # Explicit values win; None means "the default".
    assert train_config_for("strong", members=1, lr=None).members == 1
    assert train_config_for("strong", lr=None).lr == 3e-4


def test_committed_explainer_is_small_and_records_how_it_was_made():
    import json

    from whydrive.paths import VQA_DIR

    if not (VQA_DIR / "model.pt").exists():
        pytest.fail(f"{VQA_DIR} holds no model.pt: the committed explainer is missing")
    size = sum(p.stat().st_size for p in VQA_DIR.rglob("*") if p.is_file())
    assert size <= 25 * 2**20
    meta = json.loads((VQA_DIR / "model.json").read_text())
    assert any(c.startswith("whydrive vqa train") for c in meta["commands"])
    assert any(c.startswith("whydrive drive") for c in meta["commands"])
    assert (VQA_DIR / "report" / "report.md").exists()
    assert list((VQA_DIR / "report").glob("*.png"))


def test_import_whydrive_registers_the_environments():
    import gymnasium

    import whydrive  # noqa: F401

    env = gymnasium.make("whydrive/Town01-v0")
    obs, _ = env.reset(seed=0)
    assert np.isfinite(obs).all()
    env.close()


def test_segment_bootstrap_widens_the_interval_when_errors_share_a_segment():
    from whydrive.vqa.evaluate import segment_bootstrap

    segments = [f"s{i // 10}" for i in range(100)]
    together = np.array([1] * 90 + [0] * 10)  # one segment wholly wrong
    spread = np.array(([1] * 9 + [0]) * 10)  # one wrong frame in every segment
    lo, hi = segment_bootstrap(together, segments)
    assert lo <= 0.75 and hi == 1.0
    assert segment_bootstrap(spread, segments) == (0.9, 0.9)


def test_augmented_frames_are_cached_per_variant_and_drawn_alike_for_frame_and_prev(
        tiny_dataset):
    from whydrive.vqa.augment import Draw, augment_key, parse_key
    from whydrive.vqa.data import FeatureCache
    from whydrive.vqa.onnx_encoder import make_runtime_image_encoder
    from whydrive.vqa.recipes import TrainConfig, config_for
    from whydrive.vqa.train import train_vqa

    frame = "images/town01/c0_s0_f1.jpg"
    key = augment_key(2, frame, "mirror:" + frame, crop=False)
    assert parse_key(key) == (2, False, frame, "mirror:" + frame, "basic")
    assert parse_key(frame) is None and parse_key("mirror:" + frame) is None
    a, b = Draw.of(1, frame), Draw.of(1, frame)
    assert a == b and Draw.of(2, frame) != a and Draw.of(1, frame, crop=False).crop == (
        0.0, 0.0, 1.0, 1.0)
    mcfg = config_for("strong", input_hw=(64, 96))
    ckpt = train_vqa(tiny_dataset, "", mcfg, TrainConfig(epochs=2, members=1, seed=0,
                                                         augment=2), progress=False, save=False)
    assert ckpt["train_config"]["augment"] == 2
    enc = make_runtime_image_encoder(mcfg.image_encoder, mcfg.input_hw, mcfg.vgg_weights,
                                     mcfg.crop_top)
    cache = FeatureCache(tiny_dataset, enc)
    aug = [k for k in cache.keys if parse_key(k)]
    plain = [k for k in cache.keys if not parse_key(k)]
    # Two versions of every training frame and of its previous frame (the same draw).
    assert len(aug) > len(plain)
    img = cache.load(frame)
    out = cache.load(augment_key(1, frame, frame))
    assert out.shape == img.shape and np.abs(out.astype(int) - img.astype(int)).mean() > 2
    # The previous frame under its question frame's draw: the same jitter and window.
    prev = cache.load(augment_key(1, frame, "images/town01/c0_s0_f0.jpg"))
    assert np.allclose(prev.astype(float).mean() / cache.load(
        "images/town01/c0_s0_f0.jpg").astype(float).mean(),
        out.astype(float).mean() / img.astype(float).mean(), rtol=0.1)
    with pytest.raises(ValueError, match="augment"):
        train_vqa(tiny_dataset, "", mcfg, TrainConfig(augment=-1), progress=False, save=False)


def test_strong_augmentation_keeps_basic_draws_and_adds_haze_balance_and_noise(
        tiny_dataset):
    """The strong style's keys parse back with their style; its jitter, window, blur and
    JPEG are basic's for the same (variant, frame), so the two styles differ only by what
    strong adds; a hazed frame loses contrast; training with it caches strong frames."""
    from dataclasses import replace

    from whydrive.vqa.augment import Draw, augment_key, parse_key
    from whydrive.vqa.data import FeatureCache
    from whydrive.vqa.onnx_encoder import make_runtime_image_encoder
    from whydrive.vqa.recipes import TrainConfig, config_for
    from whydrive.vqa.train import train_vqa

    frame = "images/town01/c0_s0_f1.jpg"
    key = augment_key(3, frame, frame, crop=False, style="strong")
    assert parse_key(key) == (3, False, frame, frame, "strong")
    assert parse_key(augment_key(3, frame, frame)).style == "basic"
    assert augment_key(3, frame, frame) != augment_key(3, frame, frame, style="strong")
    with pytest.raises(ValueError, match="style"):
        augment_key(1, frame, frame, style="wild")
    for v in range(1, 9):
        b, s = Draw.of(v, frame), Draw.of(v, frame, style="strong")
        assert (b.brightness, b.contrast, b.saturation, b.crop, b.blur_px, b.jpeg_quality) == (
            s.brightness, s.contrast, s.saturation, s.crop, s.blur_px, s.jpeg_quality)
        assert b.haze == 0 and b.gains == (1.0, 1.0, 1.0) and b.noise_sd == 0
        assert min(s.gains) >= 0.9 and max(s.gains) <= 1.1 and 0 <= s.haze <= 0.4
    img = np.asarray(Image.open(tiny_dataset / frame).convert("RGB"))
    plain = Draw(1.0, 1.0, 1.0, (0.0, 0.0, 1.0, 1.0), 0.0, None)
    assert np.array_equal(plain.apply(img), img)
    hazed = replace(plain, haze=0.4, haze_rgb=(200.0, 200.0, 200.0)).apply(img)
    assert hazed.astype(float).std() < 0.7 * img.astype(float).std()
    noisy = replace(plain, noise_sd=5.0, noise_seed=1)
    assert np.array_equal(noisy.apply(img), noisy.apply(img))
    assert 3 < np.abs(noisy.apply(img).astype(float) - img).mean() < 6
    mcfg = config_for("strong", input_hw=(64, 96))
    ckpt = train_vqa(tiny_dataset, "", mcfg, TrainConfig(
        epochs=1, members=1, seed=0, augment=1, augment_style="strong"), progress=False,
        save=False)
    assert ckpt["train_config"]["augment_style"] == "strong"
    cache = FeatureCache(tiny_dataset, make_runtime_image_encoder(
        mcfg.image_encoder, mcfg.input_hw, mcfg.vgg_weights, mcfg.crop_top))
    assert any(k.startswith("augs1:") for k in cache.keys)
    with pytest.raises(ValueError, match="augment_style"):
        train_vqa(tiny_dataset, "", mcfg, TrainConfig(augment=1, augment_style="wild"),
                  progress=False, save=False)


def test_colour_jitter_as_one_product_matches_jitter_step_by_step(tiny_dataset):
    """`Draw.apply`'s 3x3 product is brightness, then contrast about the frame's mean,
    then saturation about each pixel's grey, as three steps in float would give them: at
    most one level apart (rounding at .5), on almost no values."""
    from dataclasses import replace

    from whydrive.vqa.augment import Draw

    img = np.asarray(Image.open(tiny_dataset / "images/town01/c0_s0_f1.jpg").convert("RGB"))
    differ = 0
    for v in range(1, 11):
        d = replace(Draw.of(v, "frame"), crop=(0.0, 0.0, 1.0, 1.0), blur_px=0.0,
                    jpeg_quality=None)
        f = img.astype(np.float64) * d.brightness
        f = (f - f.mean()) * d.contrast + f.mean()
        grey = f.mean(axis=2, keepdims=True)
        want = np.clip(np.rint((f - grey) * d.saturation + grey), 0, 255)
        diff = np.abs(d.apply(img).astype(float) - want)
        assert diff.max() <= 1
        differ += int((diff > 0).sum())
    assert differ < 1e-3 * 10 * img.size


def test_two_processes_filling_one_feature_cache_keep_each_others_chunks(tiny_dataset,
                                                                         tmp_path):
    """Two caches opened on the same directory before either writes (two evaluations side
    by side): each adds its own chunk under the lock, and a cache opened afterwards holds
    both sets of frames with the features of each. Unlocked, the second took the first's
    chunk name and overwrote it."""
    import shutil

    from whydrive.vqa.data import FeatureCache
    from whydrive.vqa.onnx_encoder import make_runtime_image_encoder
    from whydrive.vqa.recipes import config_for

    root = tmp_path / "ds"
    shutil.copytree(tiny_dataset, root, ignore=shutil.ignore_patterns("features"))
    keys = sorted(str(p.relative_to(root)) for p in (root / "images").rglob("*.jpg"))[:8]
    mcfg = config_for("strong", input_hw=(64, 96))
    enc = make_runtime_image_encoder(mcfg.image_encoder, mcfg.input_hw, mcfg.vgg_weights,
                                     mcfg.crop_top)
    a, b = FeatureCache(root, enc), FeatureCache(root, enc)
    a.ensure(keys[:4], progress=False)
    b.ensure(keys[4:], progress=False)
    both = FeatureCache(root, enc)
    assert sorted(both.keys) == keys and len(both.chunks) == 2
    for cache, part in ((a, keys[:4]), (b, keys[4:])):
        p_own, g_own = cache.get(part)
        p_all, g_all = both.get(part)
        assert torch.equal(p_own, p_all) and torch.equal(g_own, g_all)
