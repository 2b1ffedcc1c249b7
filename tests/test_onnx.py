"""ONNX Runtime answering (whydrive.vqa.onnx_encoder): the same answers as torch, exported
graphs cached and checked, torch when ONNX Runtime is missing or not wanted."""

import logging
import os
import sys

import numpy as np
import pytest
import torch
from torch import nn

from whydrive.vqa import onnx_encoder as ox

pytest.importorskip("onnxruntime")
pytest.importorskip("onnx")

HW, CROP = (192, 448), 0.4  # the faithful recipe's input


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    """One cache folder for the module (each export is seconds), through $WHYDRIVE_CACHE."""
    mp = pytest.MonkeyPatch()
    root = tmp_path_factory.mktemp("cache")
    mp.setenv("WHYDRIVE_CACHE", str(root))
    mp.delenv(ox.RUNTIME_ENV, raising=False)
    yield root / "onnx"
    mp.undo()


@pytest.fixture(scope="module")
def one_thread():
    # Two torch threads on 2 shared cores can take 10x longer (spinning OpenMP workers).
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def frames(town01) -> list[np.ndarray]:
    """Two rendered 640x480 frames of town01 and two random ones."""
    from whydrive.sensors.camera import render_route_frame

    rng = np.random.default_rng(1)
    real = [render_route_frame(town01, seed=s, at_m=25.0) for s in (3, 4)]
    return real + [rng.integers(0, 256, (480, 640, 3), dtype=np.uint8) for _ in range(2)]


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """An untrained faithful-recipe checkpoint (2 heads) whose output layers are scaled up,
    so that its answers are as confident as a trained model's, not flat."""
    from whydrive.bench.vqa import synthetic_checkpoint
    from whydrive.vqa.checkpoint import CHECKPOINT_FILE

    d = synthetic_checkpoint(tmp_path_factory.mktemp("ck"), members=2, n_answers=12,
                             crop_top=CROP, input_hw=HW)
    ck = torch.load(d / CHECKPOINT_FILE, weights_only=False)
    for k, v in ck["state_dict"].items():
        if k.endswith("head.4.weight"):
            v.mul_(200.0)
    torch.save(ck, d / CHECKPOINT_FILE)
    return d


def test_answers_equal_torch_within_1e_4(cache, one_thread, frames, checkpoint):
    from whydrive.vqa.explainer import Explainer

    onnx, ref = Explainer(checkpoint, runtime="onnx"), Explainer(checkpoint, runtime="torch")
    assert [ox.runtime_of(p) for p in (onnx.encoder, onnx.head)] == ["onnx", "onnx"]
    assert [ox.runtime_of(p) for p in (ref.encoder, ref.sentences, ref.head)] == ["torch"] * 3
    qs = ["Why is the car doing this?", "Why is it slowing down?",
          "What is the car about to do next?", "Is it turning left at the junction?"]
    prev = frames[1:] + frames[:1]
    p_onnx = onnx.probabilities(frames, qs, prev)
    p_ref = ref.probabilities(frames, qs, prev)
    assert ox.runtime_of(onnx.sentences) == "onnx"
    assert p_onnx.shape == (4, 12)
    assert p_ref.max() > 0.4  # a sharp answer: the comparison means something
    np.testing.assert_allclose(p_onnx, p_ref, rtol=0, atol=1e-4)
    # The streamed path (one frame, the previous one from the feature cache) too.
    a = onnx.explain(frames[0], qs[0], prev_frame=frames[2])
    b = ref.explain(frames[0], qs[0], prev_frame=frames[2])
    assert [x.answer for x in a] == [x.answer for x in b]
    np.testing.assert_allclose([x.p for x in a], [x.p for x in b], rtol=0, atol=1e-4)
    # Features themselves, real frames included.
    pooled, grid = onnx.encoder.encode(frames)
    pooled_t, grid_t = ref.encoder.encode(frames)
    assert grid.shape == grid_t.shape == (4, 1280, 6, 14)
    np.testing.assert_allclose(grid.numpy(), grid_t.numpy(), rtol=0, atol=1e-3)
    assert onnx.encoder.cache_name == ref.encoder.cache_name == \
        "efficientnet-lite0-192x448-top0.4"
    # Its file: in the cache, named by encoder, size, crop and a key.
    assert onnx.encoder.path.parent == cache
    assert onnx.encoder.path.name.startswith("efficientnet-lite0-192x448-top0.4-")


def test_the_committed_explainer_answers_as_torch_does(cache, one_thread, frames):
    """The explainer users get (Lite0 since issue 13) through ONNX Runtime, against torch."""
    from whydrive.paths import VQA_DIR
    from whydrive.vqa.explainer import Explainer

    onnx, ref = Explainer(VQA_DIR, runtime="onnx"), Explainer(VQA_DIR, runtime="torch")
    assert onnx.config.image_encoder == "efficientnet-lite0"
    assert ox.runtime_of(onnx.encoder) == "onnx"
    q = ["Why is the car doing this?"] * 2
    p_onnx = onnx.probabilities(frames[:2], q, frames[2:])
    p_ref = ref.probabilities(frames[:2], q, frames[2:])
    np.testing.assert_allclose(p_onnx, p_ref, rtol=0, atol=1e-4)


def test_the_cached_encoder_is_reused(cache, one_thread):
    first = ox.make_runtime_image_encoder("efficientnet-lite2", HW, crop_top=CROP)
    enc = ox.make_runtime_image_encoder("efficientnet-lite2", HW, crop_top=CROP)
    assert isinstance(enc, ox.OnnxImageEncoder) and not enc.rebuilt
    assert enc.path == first.path and enc.path.exists()
    assert sorted(p.name for p in cache.iterdir() if p.name.startswith(".")) == []


class _Tiny(nn.Module):
    def __init__(self, seed: int) -> None:
        super().__init__()
        self.fc = nn.Linear(4, 3)
        rng = np.random.default_rng(seed)  # not torch's global generator: threads share it
        with torch.no_grad():
            self.fc.weight.copy_(torch.from_numpy(rng.standard_normal((3, 4))))
            self.fc.bias.copy_(torch.from_numpy(rng.standard_normal(3)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.fc(x))


def _tiny_graph(folder, seed: int = 0) -> ox.CachedGraph:
    m = _Tiny(seed)
    probe = {"x": np.linspace(-1, 1, 8, dtype=np.float32).reshape(2, 4)}
    return ox.CachedGraph("tiny", ox.weights_key("tiny", m), m, probe, ["y"], folder,
                          threads=1)


def test_a_corrupt_or_stale_cached_file_is_rebuilt(tmp_path, caplog):
    g = _tiny_graph(tmp_path)
    assert g.rebuilt and g.path.exists() and g.path.parent == tmp_path
    assert not _tiny_graph(tmp_path).rebuilt  # reused
    other = _tiny_graph(tmp_path, seed=1)  # other weights: another file, never this one
    assert other.rebuilt and other.path != g.path
    x = np.ones((3, 4), np.float32)
    np.testing.assert_allclose(g.run({"x": x})[0],
                               _Tiny(0)(torch.from_numpy(x)).detach().numpy(), atol=1e-6)

    g.path.write_bytes(g.path.read_bytes()[:100])  # a truncated file
    with caplog.at_level(logging.WARNING, logger=ox.log.name):
        again = _tiny_graph(tmp_path)
    assert again.rebuilt and "unusable" in caplog.text
    assert not _tiny_graph(tmp_path).rebuilt  # the rebuilt file is whole

    os.replace(other.path, g.path)  # a valid graph under the wrong name (other weights)
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger=ox.log.name):
        again = _tiny_graph(tmp_path)
    assert again.rebuilt and "key" in caplog.text
    np.testing.assert_allclose(again.run({"x": x})[0], g.run({"x": x})[0], atol=1e-6)
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def test_an_unwritable_cache_still_gives_a_session(tmp_path, caplog):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    with caplog.at_level(logging.WARNING, logger=ox.log.name):
        g = _tiny_graph(blocker / "onnx")
    assert g.rebuilt and "from memory" in caplog.text
    assert g.run({"x": np.zeros((1, 4), np.float32)})[0].shape == (1, 3)


def test_torch_when_onnxruntime_is_missing(monkeypatch, caplog, checkpoint, cache):
    from whydrive.vqa.explainer import Explainer

    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # import fails
    monkeypatch.setattr(ox, "_missing_said", False)
    with caplog.at_level(logging.WARNING, logger=ox.log.name):
        ex = Explainer(checkpoint)
        p = ex.probabilities([np.zeros((480, 640, 3), np.uint8)], ["Why?"])
    assert [ox.runtime_of(x) for x in (ex.encoder, ex.sentences, ex.head)] == ["torch"] * 3
    assert ex.head is ex.model and p.shape == (1, 12)
    lines = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(lines) == 1 and "onnxruntime" in lines[0] and "torch" in lines[0], lines


def test_torch_when_an_export_fails(monkeypatch, caplog, cache):
    def broken(*args, **kw):
        raise RuntimeError("exporter broke")

    monkeypatch.setattr(torch.onnx, "export", broken)
    with caplog.at_level(logging.WARNING, logger=ox.log.name):
        enc = ox.make_runtime_image_encoder("efficientnet-lite2", (64, 96), crop_top=0.25)
    assert ox.runtime_of(enc) == "torch" and enc.cache_name.endswith("-top0.25")
    lines = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(lines) == 1 and "exporter broke" in lines[0] and "using torch" in lines[0]
    assert enc.encode([np.zeros((480, 640, 3), np.uint8)])[1].shape == (1, 1280, 2, 3)


def test_runtime_can_be_chosen(monkeypatch, checkpoint):
    monkeypatch.setenv(ox.RUNTIME_ENV, "torch")
    assert ox.chosen_runtime() == "torch"
    enc = ox.make_runtime_image_encoder("efficientnet-lite2", (64, 96))
    assert ox.runtime_of(enc) == "torch"
    assert ox.runtime_of(ox.make_runtime_sentences()) == "torch"
    assert ox.chosen_runtime("onnx") == "onnx"  # an explicit choice wins over the variable
    monkeypatch.setenv(ox.RUNTIME_ENV, "tensorrt")
    with pytest.raises(ValueError, match="WHYDRIVE_RUNTIME is 'tensorrt', expected onnx"):
        ox.chosen_runtime()
    monkeypatch.setenv(ox.THREADS_ENV, "many")
    with pytest.raises(ValueError, match="WHYDRIVE_ORT_THREADS is 'many'"):
        ox.default_threads()


def test_the_paper_model_stays_on_torch(cache):
    from whydrive.vqa.models import ModelConfig, PaperVQA

    paper = PaperVQA(ModelConfig(kind="paper"), 1280, 10, 5)
    assert ox.make_runtime_head(paper, (1280, 6, 8), runtime="onnx") is paper


def test_bad_frames_get_a_clear_error():
    with pytest.raises(ValueError, match=r"image frame 0 is float32 \(4, 4\), expected uint8"):
        ox.crop_and_resize([np.zeros((4, 4), np.float32)], (4, 4), 0.0)


def test_cache_dir_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.delenv("WHYDRIVE_CACHE", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert ox.cache_dir() == tmp_path / "whydrive" / "onnx"
    monkeypatch.setenv("WHYDRIVE_CACHE", str(tmp_path / "w"))
    assert ox.cache_dir() == tmp_path / "w" / "onnx"


def test_exports_racing_for_one_file_both_work(tmp_path):
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(4) as pool:
        graphs = list(pool.map(lambda _: _tiny_graph(tmp_path), range(4)))
    assert len({g.path for g in graphs}) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == [graphs[0].path.name]
    assert not _tiny_graph(tmp_path).rebuilt
