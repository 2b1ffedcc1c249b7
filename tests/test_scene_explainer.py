"""The scene explainer on real recorded traffic frames: it answers each family from the
frame and the question, points at the object, refuses what it cannot tell, and its cause
answers are checked on frames re-rendered without their cause."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import one_torch_thread
from typer.testing import CliRunner

from whydrive.dataset.scene import FAMILIES, REFUSAL
from whydrive.vqa.data import read_split
from whydrive.vqa.encoders import load_rgb
from whydrive.vqa.grounding import GridGeometry, cell_targets, decode, iou, pointing_hit
from whydrive.vqa.refusal import fit_refusal


def test_grid_geometry_targets_and_decoding_round_trip():
    geo = GridGeometry((480, 640), 0.2, (8, 14))
    box = (300.0, 250.0, 340.0, 290.0)
    g = geo.to_grid(box)
    assert np.allclose(geo.to_frame(g), box)
    weights, reg = cell_targets(g, geo.grid_hw)
    assert weights.sum() == pytest.approx(1.0) and (weights > 0).sum() <= 4
    k = int(weights.argmax())
    # A perfect pointer and box head at the best cell give the box back.
    ground = np.full((1, 8 * 14), -10.0, dtype=np.float32)
    ground[0, k] = 10.0
    import torch

    ev = decode(torch.from_numpy(ground), torch.from_numpy(reg[None]),
                torch.tensor([5.0]), geo)[0]
    assert iou(ev.box, box) > 0.99 and pointing_hit(ev.point, box, 0.0)
    assert ev.heat.shape == (8, 14) and ev.p_object > 0.99
    # Cut off by the crop: nothing of the box is in the encoder's view.
    assert geo.to_grid((10.0, 0.0, 50.0, 80.0)) is None
    assert not pointing_hit((0.0, 0.0), box) and pointing_hit((290.0, 245.0), box)


def test_refusal_calibration_on_the_sentence_encoder():
    from whydrive.vqa.encoders import SentenceEmbeddings

    emb = SentenceEmbeddings()
    qs = ["Why is the car stopping?", "What makes the car stopping?", "Is there a car ahead?",
          "Is a car in front of us?", "How many cars can you see?", "How many cars are visible?",
          "What colour is the traffic light ahead?", "Is there a pedestrian on the road?",
          "What is the driver's name?", "Will it rain tomorrow?", "asdfgh qwerty?"]
    answerable = [True] * 8 + [False] * 3
    model = fit_refusal(qs, qs, answerable, lambda x: emb(x).numpy(),
                        ["Yes.", REFUSAL, "No."])
    cal = model.calibration
    assert cal["unanswerable_similarity_max"] < model.s0 < cal["answerable_similarity_min"] + 0.05
    far = model.p_far(emb(["What is the capital of France?", "Is there a car in front?"]))
    assert far[0] > 0.5 > far[1]
    p = model.apply(np.array([[0.9, 0.05, 0.05]]), emb(["What is the capital of France?"]))
    assert p.sum() == pytest.approx(1.0) and p[0].argmax() == 1
    # No unanswerable question to calibrate on: no refusal model.
    assert fit_refusal(qs[:3], qs[:3], [True] * 3, lambda x: emb(x).numpy(),
                       [REFUSAL]) is None


def test_every_phrasing_is_keyed_to_its_own_kind_of_question():
    from whydrive.dataset.scene import CAUSE_NAMED, WHY_VERB, T, template_key

    for key, (train, para) in T.items():
        for t in (*train, *para):
            for v, c in zip(WHY_VERB.values(), CAUSE_NAMED.values(), strict=False):
                assert template_key(t.format(v=v, c=c)) == key, (t, v, c)
    assert template_key("What is the weather on Mars?") == ""


def test_refusal_leaves_each_kind_of_question_out_so_new_phrasings_stay_answerable():
    from whydrive.dataset.scene import template_key
    from whydrive.vqa.encoders import SentenceEmbeddings

    emb = SentenceEmbeddings()
    qs = ["What is the car doing?", "What is the vehicle doing right now?",
          "Describe the car's action.", "Is there a car ahead?", "Is a car in front of us?",
          "How many cars can you see?", "How many cars are visible?",
          "What colour is the traffic light ahead?", "Is the light ahead red, yellow or green?",
          "What is the driver's name?", "Will it rain tomorrow?", "asdfgh qwerty?"]
    kinds = [template_key(q) or q for q in qs]
    assert kinds[:3] == ["action"] * 3 and kinds[9:] == ["unanswerable"] * 3
    answerable = [True] * 9 + [False] * 3
    by_phrasing = fit_refusal(qs, qs, answerable, lambda x: emb(x).numpy(), ["Yes.", REFUSAL])
    by_kind = fit_refusal(qs, kinds, answerable, lambda x: emb(x).numpy(), ["Yes.", REFUSAL])
    # A phrasing's siblings say the same in nearly the same words: leaving only the phrasing
    # out overestimates how close a passenger's own words come.
    assert (by_kind.calibration["answerable_similarity_min"]
            < by_phrasing.calibration["answerable_similarity_min"] - 0.2)
    assert by_kind.s0 < by_phrasing.s0
    fresh, far = emb(["Tell me what the ego vehicle is doing.",
                      "What is the capital of France?"])[:, None]
    assert by_kind.p_far(fresh)[0] < by_phrasing.p_far(fresh)[0] < 0.5
    assert by_kind.p_far(far)[0] > 0.9


def test_scene_evaluation_reports_families_grounding_and_refusals(scene, scene_model):
    import pandas as pd

    from whydrive.vqa.scene_eval import evaluate_scene

    _, ds, _ = scene
    res = evaluate_scene(scene_model, ds, "test", baselines=False, progress=False)
    items = read_split(ds, "test")
    fams = {it.family for it in items}
    assert set(res["per_family"]) == fams and fams <= set(FAMILIES)
    for f, row in res["per_family"].items():
        assert 0 <= row["accuracy"] <= 1 and 0 <= row["majority"] <= 1 and "ece" in row
        # The split's own most common answer: no constant answer scores more there.
        shares = pd.Series([i.answer for i in items if i.family == f]).value_counts(
            normalize=True)
        assert row["split_majority"] == pytest.approx(shares.iloc[0])
        assert row["majority"] <= row["split_majority"] + 1e-12
    assert sum(r["n"] for r in res["per_family"].values()) == len(items)
    # Per town: the families' questions of each town, which together give the family's.
    per_town = res["per_town_family"]
    assert set(per_town) == {it.town for it in items}
    for f, row in res["per_family"].items():
        cells = [per_town[t][f] for t in per_town if f in per_town[t]]
        assert sum(c["n"] for c in cells) == row["n"]
        assert sum(c["n"] * c["accuracy"] for c in cells) == pytest.approx(
            row["n"] * row["accuracy"])
    g = res["grounding"]
    assert g["questions"] == sum(it.box is not None for it in items) > 0
    assert 0 <= g["pointing_strict"] <= g["pointing"] <= 1
    # Trained on these templates, the unanswerable ones are refused, the rest mostly not.
    assert res["refusal"]["unanswerable_refused"] > 0.9
    assert res["refusal"]["answerable_refused"] < 0.2
    # On the frames it learnt from, better than each family's majority answer: the answers
    # use the frame (400 frames are too few to ask that of town02's).
    fit = evaluate_scene(scene_model, ds, "train", baselines=False, progress=False)
    train = read_split(ds, "train")
    maj = np.mean([fit["per_family"][it.family]["majority"] for it in train])
    assert fit["accuracy"] > maj + 0.05


def test_explainer_answers_by_question_points_and_refuses(scene, scene_model):
    from whydrive.vqa.explainer import Explainer

    _, ds, _ = scene
    ex = Explainer(scene_model)
    assert ex.far_signals is False  # its drives drew no far-side heads
    items = [it for it in read_split(ds, "test") if it.box is not None]
    it = items[0]
    frame, prev = load_rgb(ds / it.image), load_rgb(ds / it.prev_image)
    qs = ["How many cars can you see?", "Is there a car ahead?", "What is the driver's name?",
          "What is the capital of France?"]
    p, ev = ex.answer([frame] * 4, qs, [prev] * 4)
    top = [ex.answers[i] for i in p.argmax(1)]
    assert top[0] in ("0.", "1.", "2.", "3 or more.") and top[1] in ("Yes.", "No.")
    assert top[2] == REFUSAL and top[3] == REFUSAL
    assert np.allclose(p.sum(1), 1.0, atol=1e-5)
    for e in ev:
        assert e.heat.sum() == pytest.approx(1.0, abs=1e-4)
        x0, y0, x1, y1 = e.box
        assert 0 <= x0 <= x1 <= frame.shape[1] and 0 <= y0 <= y1 <= frame.shape[0]


def test_vqa_refusal_refits_only_the_refusal(scene, scene_model, tmp_path):
    import shutil

    import torch

    from whydrive.cli import app
    from whydrive.dataset.scene import template_key
    from whydrive.vqa.checkpoint import load_checkpoint
    from whydrive.vqa.encoders import SentenceEmbeddings
    from whydrive.vqa.refusal import RefusalModel

    _, ds, _ = scene
    shutil.copytree(scene_model, tmp_path / "m")
    _, before = load_checkpoint(tmp_path / "m")
    # As an older model: its refusal calibrated leaving out each phrasing alone.
    items = read_split(ds, "train")
    emb = SentenceEmbeddings()
    old = fit_refusal([i.question for i in items], [i.question for i in items],
                      [i.family != "unanswerable" for i in items],
                      lambda x: emb(x).numpy(), before["answers"])
    torch.save({**before, "refusal": old.to_dict()}, tmp_path / "m" / "model.pt")
    for target in (tmp_path / "m" / "model.pt", tmp_path / "m"):  # a file or a directory
        r = CliRunner().invoke(app, ["vqa", "refusal", "--model", str(target), "--data",
                                     str(ds)])
        assert r.exit_code == 0, r.output
        res = json.loads(r.stdout.strip().splitlines()[-1])
        _, after = load_checkpoint(tmp_path / "m")
        assert res["new"] == after["refusal"]["calibration"]
        # As training fits it (MiniLM batches the questions otherwise: float noise).
        assert res["new"]["threshold"] == pytest.approx(
            before["refusal"]["calibration"]["threshold"], abs=1e-5)
        assert all(torch.equal(after["state_dict"][k], v)
                   for k, v in before["state_dict"].items())
    assert res["new"]["threshold"] < old.s0  # leaving kinds out reaches lower
    kinds = {template_key(i.question) for i in items}
    assert "" not in kinds and len(kinds) > 5
    assert RefusalModel.from_dict(after["refusal"]).s0 == pytest.approx(res["new"]["threshold"])


def test_cli_scene_evaluate_and_counterfactual_faithfulness(scene, scene_model, tmp_path):
    from whydrive.cli import app

    drives, ds, _ = scene
    r = CliRunner().invoke(app, ["vqa", "evaluate", "--model", str(scene_model), "--data",
                                 str(ds), "--no-baselines", "--json", "--out",
                                 str(tmp_path / "rep")])
    assert r.exit_code == 0, r.output
    res = json.loads(r.output.strip().splitlines()[-1])
    assert "per_family" in res and "grounding" in res and "cause_confusion" in res
    report = (tmp_path / "rep" / "report.md").read_text()
    assert report.count("| ") > 10
    assert ("## Per town" in report) == (len(res["per_town_family"]) > 1)
    # Every question's prediction, for reading the misses: the same accuracy and confusion.
    import csv

    with (tmp_path / "rep" / "predictions.csv").open() as f:
        rows = list(csv.DictReader(f))
    items = read_split(ds, "test")
    assert [int(r["question_id"]) for r in rows] == [it.question_id for it in items]
    assert sum(int(r["correct"]) for r in rows) / len(rows) == pytest.approx(res["accuracy"])
    assert all((r["predicted"] == r["answer"]) == (r["correct"] == "1") for r in rows)
    cc = res["cause_confusion"]
    for r in rows:
        if r["family"] == "cause" and r["predicted_cause"]:
            i, j = cc["labels"].index(r["cause"]), cc["labels"].index(r["predicted_cause"])
            assert cc["matrix"][i][j] > 0
    assert all(r["point"] for r in rows)  # the grounding head points for every question
    # On another machine the dataset a model names is often absent (a committed model's
    # runs/...): its majority answers then come from --train-data, with a clear word if not.
    import shutil

    import torch

    moved = tmp_path / "moved"
    shutil.copytree(scene_model, moved)
    ck = torch.load(moved / "model.pt", weights_only=False)
    ck["dataset"] = str(tmp_path / "gone")
    torch.save(ck, moved / "model.pt")
    args = ["vqa", "evaluate", "--model", str(moved), "--data", str(ds), "--no-baselines",
            "--json"]
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 2 and "--train-data" in r.output and "gone" in r.output, r.output
    r = CliRunner().invoke(app, [*args, "--train-data", str(ds)])
    assert r.exit_code == 0, r.output
    again = json.loads(r.output.strip().splitlines()[-1])
    assert {f: v["majority"] for f, v in again["per_family"].items()} == \
        {f: v["majority"] for f, v in res["per_family"].items()}
    r = CliRunner().invoke(app, ["vqa", "faithfulness", "--model", str(scene_model),
                                 "--drives", str(drives[1]), "--protocol", "scene",
                                 "--every", "4", "--json", "--out", str(tmp_path / "f")])
    assert r.exit_code == 0, r.output
    res = json.loads(r.output.strip().splitlines()[-1])
    assert 0 <= res["cause_agreement"] <= 1 and res["frames"] > 0
    assert "maneuver" in res and "mirror_swap_rate" in res["maneuver"]
    cf = res.get("counterfactual")
    if cf:  # the expert's drives here may hold no actor or light cause
        assert cf["replay_logged_diff_max"] < 3.0
        assert cf["frames_cause_in_view"] <= cf["frames"]
    it = next(i for i in read_split(ds, "test") if i.box is not None)
    r = CliRunner().invoke(app, ["vqa", "ask", "--model", str(scene_model), "--image",
                                 str(ds / it.image), "--prev-image", str(ds / it.prev_image),
                                 "--question", "What is the capital of France?", "--json"])
    assert r.exit_code == 0, r.output
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert res["top5"][0]["answer"] == REFUSAL and "evidence" in res
    r = CliRunner().invoke(app, ["vqa", "faithfulness", "--model", str(scene_model),
                                 "--drives", str(drives[1]), "--protocol", "causes",
                                 "--out", str(tmp_path / "g")])
    assert r.exit_code == 2 and "--protocol" in r.output


def test_dashboard_in_traffic_points_suggests_and_logs_scene_fields(scene_model, tmp_path):
    import shutil
    import sqlite3
    import time

    import torch
    from fastapi.testclient import TestClient

    from whydrive.serve import forensic
    from whydrive.serve.app import create_app
    from whydrive.serve.questions import SCENE_ACTION

    db = tmp_path / "f.db"
    # A model that learnt from drives with far-side heads gets them in the live drive too
    # (unless `serve --no-far-signals`).
    far_model = tmp_path / "far-model"
    shutil.copytree(scene_model, far_model)
    ckpt = torch.load(far_model / "model.pt", weights_only=False)
    ckpt["world"] = {"far_signals": True}
    torch.save(ckpt, far_model / "model.pt")
    app = create_app("expert", far_model, "town01", db, traffic="busy")
    with TestClient(app) as c:
        deadline = time.monotonic() + 90
        while c.get("/api/state").json().get("frames", 0) < 3 and time.monotonic() < deadline:
            time.sleep(0.2)
        state = c.get("/api/state").json()
        assert state["error"] is None and state["far_signals"] is True
        assert state["traffic"] == "busy" and SCENE_ACTION in state["suggested"]
        assert "longitudinal_action" in state
        for q, fam in (("Why is the car stopping?", "cause"),
                       ("How many cars can you see?", "count"),
                       ("What is the capital of France?", None)):
            r = c.post("/api/ask", json={"question": q})
            assert r.status_code == 200, r.text
            body = r.json()
            assert body["family"] == fam
            if fam is None:
                assert body["answer"] == REFUSAL and body["agree"] is None
            if body["box"] is not None:
                x0, y0, x1, y1 = body["box"]
                assert 0 <= x0 <= x1 <= 640 and 0 <= y0 <= y1 <= 480
                assert c.get(f"/api/frames/{body['frame']['file']}").status_code == 200
        assert c.get("/api/frames/../f.db").status_code == 404
        # The automatic explanation fires on the first action of the drive.
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            auto = [x for x in c.get("/api/log").json() if x["kind"] == "auto"]
            if auto:
                break
            time.sleep(0.3)
        assert auto and auto[0]["question"] in (SCENE_ACTION, *(
            f"Why is the car {v}?" for v in ("stopping", "slowing down", "waiting",
                                             "moving off")))
        assert {"family", "cause", "actor_id", "box", "logged_cause"} <= set(auto[0])
    ok, msg = forensic.verify(db)
    assert ok, msg
    # The chain covers the scene fields: editing one breaks it.
    with sqlite3.connect(db) as conn:
        n = conn.execute("UPDATE records SET body = replace(body, '\"family\":\"count\"', "
                         "'\"family\":\"cause\"') WHERE body LIKE '%\"family\":\"count\"%'"
                         ).rowcount
    assert n == 1
    ok, msg = forensic.verify(db)
    assert (not ok and "edited" in msg) or "hash" in msg


def test_committed_scene_explainer_loads_points_and_refuses(scene):
    from whydrive.paths import SCENE_VQA_DIR
    from whydrive.vqa.explainer import Explainer

    if not (SCENE_VQA_DIR / "model.pt").exists():
        pytest.fail(f"{SCENE_VQA_DIR} holds no model.pt: the committed scene explainer is "
                    f"missing")
    size = sum(p.stat().st_size for p in SCENE_VQA_DIR.rglob("*") if p.is_file())
    assert size <= 25 * 2**20
    meta = json.loads((SCENE_VQA_DIR / "model.json").read_text())
    assert any(c.startswith("whydrive vqa train") for c in meta["commands"])
    assert (SCENE_VQA_DIR / "report" / "test" / "report.md").exists()
    ex = Explainer(SCENE_VQA_DIR)
    assert ex.protocol == "scene" and ex.grounding and ex.refusal is not None
    _, ds, _ = scene
    it = next(i for i in read_split(ds, "test") if i.family == "exist" and i.box is not None)
    frame, prev = load_rgb(ds / it.image), load_rgb(ds / it.prev_image)
    p, ev = ex.answer([frame] * 2, [it.question, "What does the passenger want for dinner?"],
                      [prev] * 2)
    top = [ex.answers[i] for i in p.argmax(1)]
    assert top[0] in ("Yes.", "No.") and top[1] == REFUSAL
    assert ev[0].heat.shape == tuple(ex.geometry.grid_hw)


def test_fine_cells_keep_the_stride_16_grid_and_point_on_it(scene, tmp_path):
    """`efficientnet-lite0+s16`: the stride-16 block rides in the cached grid, unpacked
    exactly; a model on it attends and points over four times the cells, through training,
    ONNX Runtime and the explainer alike."""
    import torch

    from whydrive.vqa.checkpoint import load_checkpoint
    from whydrive.vqa.encoders import make_image_encoder, pack_fine, unpack_fine
    from whydrive.vqa.explainer import Explainer
    from whydrive.vqa.onnx_encoder import make_runtime_head, make_runtime_image_encoder
    from whydrive.vqa.recipes import config_for, train_config_for
    from whydrive.vqa.train import train_vqa

    coarse, fine = torch.randn(2, 5, 3, 4), torch.randn(2, 3, 6, 8)
    c2, f2 = unpack_fine(pack_fine(coarse, fine), 5)
    assert torch.equal(c2, coarse) and torch.equal(f2, fine)

    _, ds, _ = scene
    it = next(i for i in read_split(ds, "test") if i.box is not None)
    frame = load_rgb(ds / it.image)
    plain = make_image_encoder("efficientnet-lite0", (128, 224), crop_top=0.2)
    enc = make_image_encoder("efficientnet-lite0+s16", (128, 224), crop_top=0.2)
    seen = {}
    hook = enc.net._blocks[enc.fine_block].register_forward_hook(
        lambda m, i, o: seen.update(fine=o))
    _, g = enc.encode([frame])
    hook.remove()
    c, f = unpack_fine(g)
    assert g.shape == (1, 1280 + 4 * 112, 4, 7) and f.shape == (1, 112, 8, 14)
    assert torch.equal(f, seen["fine"]) and torch.allclose(c, plain.encode([frame])[1])
    _, g_onnx = make_runtime_image_encoder("efficientnet-lite0+s16", (128, 224),
                                           crop_top=0.2, runtime="onnx").encode([frame])
    assert (g_onnx - g).abs().max() < 1e-3
    with pytest.raises(ValueError, match="multiple of 32"):
        make_image_encoder("efficientnet-lite0+s16", (120, 224))

    out = tmp_path / "fine"
    with one_torch_thread():
        train_vqa(ds, out, config_for("strong", ds, input_hw=(128, 224),
                                      image_encoder="efficientnet-lite0+s16"),
                  train_config_for("strong", ds, epochs=2, lr=2e-3, batch_size=32,
                                   select="accuracy"), progress=False)
    model, ckpt = load_checkpoint(out)
    assert ckpt["grid_hw"] == [4, 7] and model.cfg.pointer_hw((4, 7)) == (8, 14)
    acc = [h["val_accuracy"] for h in ckpt["history"]]
    assert ckpt["best_epoch"] == acc.index(max(acc))  # --select accuracy
    ex = Explainer(out)
    assert ex.geometry.grid_hw == (8, 14)
    prev = load_rgb(ds / it.prev_image)
    p, ev = ex.answer([frame], [it.question], [prev])
    assert ev[0].heat.shape == (8, 14) and ev[0].heat.sum() == pytest.approx(1.0, abs=1e-4)
    # The answer head exports with the packed grid as its input and answers as torch does.
    model.eval()
    head = make_runtime_head(model, (1280 + 448, 4, 7), runtime="onnx")
    b = {"qvec": torch.nn.functional.normalize(torch.randn(2, 384), dim=1),
         "grid": 6 * torch.rand(2, 1728, 4, 7), "prev_grid": 6 * torch.rand(2, 1728, 4, 7)}
    assert (head(b) - model(b)).abs().max() < 1e-4


def test_colour_maxima_keep_one_lit_lamp_in_its_cell():
    """A 2-pixel red or green lamp on grey keeps its hue in its own stride-16 cell and
    nowhere else; the +s16c encoder is the +s16 one with those maps packed after it, through
    torch and ONNX Runtime alike."""
    import torch

    from whydrive.vqa.encoders import (
        COLOUR_CHANNELS,
        colour_maxima,
        make_image_encoder,
        unpack_fine,
    )
    from whydrive.vqa.onnx_encoder import make_runtime_image_encoder

    frame = np.full((128, 224, 3), 110, dtype=np.uint8)
    frame[20:22, 70:72] = (240, 30, 20)  # a red lamp in cell (1, 4)
    frame[100:102, 200:202] = (20, 220, 60)  # a green one in cell (6, 12)
    enc = make_image_encoder("efficientnet-lite0+s16c", (128, 224))
    maps = colour_maxima(enc.preprocess([frame]))[0]
    assert maps.shape == (COLOUR_CHANNELS, 8, 14)
    red, green = maps[0], maps[1]
    assert red[1, 4] > 1.0 and green[6, 12] > 1.0
    red[1, 4], green[6, 12] = 0, 0
    assert red.max() < 1e-6 and green.max() < 1e-6  # grey has no excess of any primary
    plain = make_image_encoder("efficientnet-lite0+s16", (128, 224))
    _, g = enc.encode([frame])
    _, gp = plain.encode([frame])
    assert g.shape == (1, 1280 + 4 * (112 + COLOUR_CHANNELS), 4, 7) and enc.channels == g.shape[1]
    assert torch.equal(g[:, :gp.shape[1]], gp)
    _, f = unpack_fine(g)
    assert torch.allclose(f[0, 112:], colour_maxima(enc.preprocess([frame]))[0])
    _, g_onnx = make_runtime_image_encoder("efficientnet-lite0+s16c", (128, 224),
                                           runtime="onnx").encode([frame])
    assert (g_onnx - g).abs().max() < 1e-3


def test_counting_pathway_sums_cells_that_follow_the_count():
    """On grids where the answer is how many of 8 cells are lit (0-3), a strong model with
    `count_cells` answers, and its count maps' totals rise with the number of lit cells
    (seeded; a few seconds). (The layout pathway can count 8 cells by itself; the test is
    that the maps are per-cell scores summed, not that they beat it here.)"""
    import torch

    from whydrive.vqa.models import COUNT_MAPS, ModelConfig, StrongVQA

    def data(n: int, seed: int) -> tuple[dict, torch.Tensor]:
        g = torch.Generator().manual_seed(seed)
        k = torch.randint(0, 4, (n,), generator=g)
        grid = 0.1 * torch.randn(n, 8, 2, 4, generator=g)
        for i in range(n):
            cells = torch.randperm(8, generator=g)[:k[i]]
            grid[i, 0].view(-1)[cells] += 2.0
        return {"qvec": torch.ones(n, 16), "grid": grid, "prev_grid": grid}, k

    torch.manual_seed(0)
    cfg = ModelConfig(kind="strong", use_prev_frame=False, count_cells=True)
    model = StrongVQA(cfg, 8, (2, 4), 16, 4, dim=64)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    x, y = data(2048, 0)
    for _ in range(6):
        for i in range(0, 2048, 64):
            b = {k: v[i:i + 64] for k, v in x.items()}
            loss = torch.nn.functional.cross_entropy(model(b), y[i:i + 64])
            opt.zero_grad()
            loss.backward()
            opt.step()
    model.eval()
    xt, yt = data(1024, 1)
    with torch.no_grad():
        out = model.outputs(xt)
    assert float((out["logits"].argmax(1) == yt).float().mean()) > 0.9
    assert out["count_map"].shape == (1024, COUNT_MAPS, 8)
    total = out["count_map"].sum(2)
    r = max(float(torch.corrcoef(torch.stack([total[:, j], yt.float()]))[0, 1])
            for j in range(COUNT_MAPS))
    assert r > 0.9
    with torch.no_grad():
        plain = StrongVQA(ModelConfig(kind="strong", use_prev_frame=False), 8, (2, 4), 16, 4,
                          dim=64).outputs(xt)
    assert "count_map" not in plain


def test_a_model_records_whether_its_drives_drew_far_side_heads(scene, tmp_path):
    """`dataset_world`: from each source's record, or (datasets built before sources kept
    it) from the drive log's own config."""
    import shutil

    from whydrive.vqa.recipes import dataset_world

    drives, ds, _ = scene
    assert dataset_world(ds) == {"far_signals": False}
    info = json.loads((ds / "meta" / "info.json").read_text())
    assert [src["far_signals"] for src in info["sources"]] == [False, False]
    copy = tmp_path / "ds"
    (copy / "meta").mkdir(parents=True)
    far_drive = tmp_path / "far-drive"
    shutil.copytree(drives[1] / "meta", far_drive / "meta")
    dinfo = json.loads((far_drive / "meta" / "info.json").read_text())
    dinfo["config"]["far_signals"] = True
    (far_drive / "meta" / "info.json").write_text(json.dumps(dinfo))
    old = [{k: v for k, v in src.items() if k != "far_signals"} for src in info["sources"]]
    old[1]["path"] = str(far_drive)
    (copy / "meta" / "info.json").write_text(json.dumps({**info, "sources": old}))
    assert dataset_world(copy) == {"far_signals": True}
    info["sources"][0]["far_signals"] = True
    (copy / "meta" / "info.json").write_text(json.dumps(info))
    assert dataset_world(copy) == {"far_signals": True}
