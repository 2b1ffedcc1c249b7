"""Object density (`vqa.density`): the scene dataset's objects file, the density maps'
targets, and a strong model with the density head learning to count from them."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from conftest import one_torch_thread


def test_scene_dataset_lists_the_objects_its_count_questions_count(scene):
    """Every count answer of every split is what objects.json lists for its frame (capped at
    "3 or more"); counterfactual frames, whose original lost its cause, are not listed."""
    from whydrive.dataset.scene import COUNT_ANSWERS
    from whydrive.vqa.density import DENSITY_KINDS

    _, ds, _ = scene
    data = json.loads((ds / "objects.json").read_text())
    assert data["format"] == "whydrive.objects" and data["version"] == 1
    frames = data["frames"]
    checked = 0
    listed = set()
    for split in ("train", "test", "test_paraphrase"):
        with (ds / f"{split}.csv").open() as f:
            for r in csv.DictReader(f):
                if r["Path"].rsplit("/", 1)[-1].startswith("cf_"):
                    assert r["Path"] not in frames
                    continue
                listed.add(r["Path"])
                if r["Family"] != "count":
                    continue
                kind = "pedestrian" if "pedestrian" in r["Question"] or \
                    "people" in r["Question"] else "car"
                n = sum(o["kind"] in DENSITY_KINDS[kind] for o in frames[r["Path"]])
                assert r["Answer"] == COUNT_ANSWERS[min(n, 3)] + ".", (r["Path"], kind)
                checked += 1
    assert checked > 300
    assert listed == set(frames)
    assert any(len(v) for v in frames.values())


def test_density_target_puts_one_per_object_where_its_box_is():
    from whydrive.vqa.density import density_target
    from whydrive.vqa.grounding import GridGeometry

    geo = GridGeometry((480, 640), 0.2, (16, 28))
    car = (100.0, 300.0, 160.0, 340.0)
    ped = (600.0, 250.0, 610.0, 290.0)
    sky = (300.0, 10.0, 340.0, 40.0)  # above the crop: the encoder never sees it
    t = density_target([(0, car), (0, car), (1, ped), (1, sky)], geo)
    assert t.shape == (2, 16 * 28)
    assert t[0].sum() == pytest.approx(2.0, abs=1e-5)
    assert t[1].sum() == pytest.approx(1.0, abs=1e-5)
    cols = np.flatnonzero(t[0].reshape(16, 28).sum(0))
    assert cols.min() == 4 and cols.max() == 6  # x 100-160 px: 4.4-7.0 of 28 cells
    m = density_target([(1, ped)], geo, mirrored=True).reshape(2, 16, 28)
    # x 600-610 px: cell 26 of 28; mirrored, 30-40 px: cell 1 (27 - 26).
    assert t[1].reshape(16, 28).sum(0).argmax() == 26 and m[1].sum(0).argmax() == 1


def test_read_objects_refuses_what_is_not_an_objects_file(tmp_path):
    from whydrive.vqa.density import read_objects

    with pytest.raises(ValueError, match="objects.json: no such file"):
        read_objects(tmp_path)
    (tmp_path / "objects.json").write_text("{")
    with pytest.raises(ValueError, match="not JSON"):
        read_objects(tmp_path)
    (tmp_path / "objects.json").write_text(json.dumps({"format": "other", "frames": {}}))
    with pytest.raises(ValueError, match="field format"):
        read_objects(tmp_path)
    (tmp_path / "objects.json").write_text(json.dumps(
        {"format": "whydrive.objects", "frames": {"a.jpg": [{"kind": "car", "box": [1, 2]}]}}))
    with pytest.raises(ValueError, match=r"a\.jpg: box \[1, 2\]"):
        read_objects(tmp_path)


@pytest.mark.parametrize("kernel", [1, 3])
def test_density_head_learns_to_count_lit_cells(kernel):
    """Grids where 0-5 of 8 cells are lit, the lit cells as objects: trained on the density
    loss alone, each grid's map, rounded, sums to its count (seeded; seconds)."""
    import torch

    from whydrive.vqa.models import ModelConfig, StrongVQA
    from whydrive.vqa.train import _density_loss

    def data(n: int, seed: int) -> tuple[dict, torch.Tensor]:
        g = torch.Generator().manual_seed(seed)
        grid = 0.1 * torch.randn(n, 8, 2, 4, generator=g)
        target = torch.zeros(n, 2, 8)
        for i in range(n):
            cells = torch.randperm(8, generator=g)[:int(torch.randint(0, 6, (1,),
                                                                      generator=g))]
            grid[i, 0].view(-1)[cells] += 2.0
            target[i, 0, cells] = 1.0
        return ({"qvec": torch.ones(n, 16), "grid": grid, "prev_grid": grid,
                 "has_density": torch.ones(n), "density_target": target}, target)

    torch.manual_seed(0)
    model = StrongVQA(ModelConfig(kind="strong", use_prev_frame=False, object_density=True,
                                  density_kernel=kernel), 8, (2, 4), 16, 4, dim=64)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    x, _ = data(1024, 0)
    for _ in range(8):
        for i in range(0, 1024, 64):
            loss = _density_loss(model.outputs({k: v[i:i + 64] for k, v in x.items()})
                                 ["density"], {k: v[i:i + 64] for k, v in x.items()})
            opt.zero_grad()
            loss.backward()
            opt.step()
    model.eval()
    xt, yt = data(256, 1)
    with torch.no_grad():
        d = model.outputs(xt)["density"]
    assert d.shape == (256, 2, 8)
    err = (d.sum(2) - yt.sum(2)).abs()
    right = (d.sum(2).round() == yt.sum(2)).float().mean(0)
    assert float(err.mean()) < 0.2 and float(right.min()) > 0.9, (err.mean(), right)
    # Where the objects are, too: the lit cells hold most of the mass.
    assert float((d[:, 0] * yt[:, 0]).sum() / d[:, 0].sum()) > 0.9


def test_object_density_model_trains_on_a_scene_dataset_and_loads(scene, tmp_path):
    """`train_vqa` with `object_density` on the scene fixture: the maps learn the frames'
    car counts (their sums correlate with the listed counts on the training frames), and
    the checkpoint loads and answers with the density head in place."""
    import torch

    from whydrive.vqa.checkpoint import load_checkpoint
    from whydrive.vqa.data import FeatureCache
    from whydrive.vqa.density import DENSITY_KINDS, read_objects
    from whydrive.vqa.encoders import load_rgb
    from whydrive.vqa.explainer import Explainer
    from whydrive.vqa.onnx_encoder import make_runtime_image_encoder
    from whydrive.vqa.recipes import config_for, train_config_for
    from whydrive.vqa.train import train_vqa

    _, ds, _ = scene
    cfg = config_for("strong", ds, input_hw=(128, 224), object_density=True)
    with one_torch_thread():
        ckpt = train_vqa(ds, tmp_path / "m", cfg,
                         train_config_for("strong", ds, epochs=8, patience=8, lr=2e-3,
                                          batch_size=32), progress=False)
    assert ckpt["model_config"]["object_density"] is True
    model, _ = load_checkpoint(tmp_path / "m")
    objects = read_objects(ds)
    cache = FeatureCache(ds, make_runtime_image_encoder(cfg.image_encoder, cfg.input_hw,
                                                        None, cfg.crop_top))
    images = [i for i in sorted(objects) if i in cache.pos][:300]  # the training frames
    assert len(images) > 100
    _, grid = cache.get(images)
    with torch.no_grad():
        cells = model.attention.cells(grid)
        total = torch.nn.functional.softplus(model.density(cells)).sum(2)
    want = torch.tensor([[sum(k == j for k, _ in objects[i]) for j in range(len(DENSITY_KINDS))]
                         for i in images], dtype=torch.float32)
    r = float(torch.corrcoef(torch.stack([total[:, 0], want[:, 0]]))[0, 1])
    assert r > 0.7, r
    frame = load_rgb(ds / images[0])
    best = Explainer(tmp_path / "m").explain(frame, "How many cars can you see?", frame)[0]
    assert best.answer in {"0.", "1.", "2.", "3 or more."}
    from whydrive.vqa.scene_eval import evaluate_scene

    res = evaluate_scene(tmp_path / "m", ds, "test", out=tmp_path / "eval", baselines=False,
                         progress=False)
    d = res["density"]
    assert d["frames"] == len({r["Path"] for r in csv.DictReader((ds / "test.csv").open())})
    for kind in DENSITY_KINDS:
        assert 0 <= d[kind]["exact_right"] <= d[kind]["capped_right"] <= 1
        assert d[kind]["mae"] >= 0
    assert "## Object density" in (tmp_path / "eval" / "report.md").read_text()
