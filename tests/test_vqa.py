"""VQA on whydrive's own frames: the drives, dataset and checkpoint of conftest.py."""

import json
import shutil

import numpy as np
import pytest
import torch
from conftest import one_torch_thread, own_build_config, small_strong, small_training

from whydrive.vqa.checkpoint import CHECKPOINT_VERSION, load_checkpoint
from whydrive.vqa.encoders import VGG19Encoder, load_rgb
from whydrive.vqa.evaluate import expected_calibration_error, score, wilson
from whydrive.vqa.explainer import Explainer
from whydrive.vqa.recipes import baseline, config_for
from whydrive.vqa.train import train_vqa


@pytest.fixture(scope="module")
def paper_dataset(own_drives, tmp_path_factory):
    """The paper protocol on the same drives, 10 frames per category."""
    from whydrive.dataset.build import build_dataset

    out = tmp_path_factory.mktemp("paper") / "paper"
    build_dataset([own_drives["town01"], own_drives["town02"]], out,
                  own_build_config(protocol="paper", size="50", paraphrase=False))
    return out


def test_question_only_model_solves_the_paper_protocol(paper_dataset):
    """PAPER.md s.6: each paper question names its action, so the question alone gives the
    answer; a question-only model with a working tokenizer gets all of them."""
    from whydrive.vqa.checkpoint import model_from_checkpoint
    from whydrive.vqa.data import read_split
    from whydrive.vqa.evaluate import predict

    # The paper's layers at half width, without dropout: on its 5 questions this converges
    # within 7 epochs from every seed tried (0-4), in a fraction of the full model's time.
    cfg = baseline(config_for("paper", input_hw=(64, 160), hidden=512, head_hidden=512,
                              embed_dim=128, dropout=0.0), "question_only")
    with one_torch_thread():
        ck = train_vqa(paper_dataset, "", cfg, small_training(epochs=10, lr=2e-3,
                                                              val_fraction=0.0),
                       progress=False, save=False)
        items = read_split(paper_dataset, "train")
        probs = predict(model_from_checkpoint(ck), ck, paper_dataset, items, False)
    assert len({i.answer for i in items}) == 5
    assert score(items, probs, ck["answers"])["accuracy"] == 1.0


def test_checkpoint_explains_itself_and_answers(checkpoint, own_dataset, tmp_path):
    assert (checkpoint / "model.pt").exists()
    cfg = json.loads((checkpoint / "config.json").read_text())
    assert cfg["format"] == "whydrive.vqa" and cfg["seed"] == 0
    assert cfg["model_config"]["kind"] == "strong"
    model, loaded = load_checkpoint(checkpoint)
    answers = json.loads((own_dataset / "answers.json").read_text())
    assert loaded["answers"] == answers and len(loaded["vocab"]) > 0
    ex = Explainer(checkpoint)
    frame = load_rgb(next((own_dataset / "images").rglob("*.jpg")))
    with one_torch_thread():
        top = ex.explain(frame, "Why is the car doing this, please tell me?")
    assert len(top) == 5
    ps = [a.p for a in top]
    assert ps == sorted(ps, reverse=True) and 0.0 < sum(ps) <= 1.0 + 1e-6
    assert {a.answer for a in top} <= set(answers)
    assert len(ex.checkpoint_hash) == 64
    # The dataset says how far back its previous frames are; the explainer follows it.
    info = json.loads((own_dataset / "meta" / "info.json").read_text())
    assert loaded["prev_offset_s"] == info["prev_offset_s"] == 0.3
    assert ex.prev_offset_s == 0.3
    # A dataset that does not say (the imported VQA-AD frames) gets the default.
    from whydrive.dataset.build import PREV_OFFSET_S

    loaded["prev_offset_s"] = None
    (tmp_path / "m").mkdir()
    torch.save(loaded, tmp_path / "m" / "model.pt")
    assert Explainer(tmp_path / "m").prev_offset_s == PREV_OFFSET_S


def test_members_answer_with_their_mean_probabilities(own_dataset, tmp_path):
    from whydrive.vqa.checkpoint import Ensemble, model_from_checkpoint

    data = own_dataset
    with one_torch_thread():
        single = train_vqa(data, "", small_strong(), small_training(epochs=1),
                           progress=False, save=False)
        ck = train_vqa(data, tmp_path / "e", small_strong(),
                       small_training(epochs=1, members=2), progress=False)
    model, loaded = load_checkpoint(tmp_path / "e")
    assert isinstance(model, Ensemble) and len(model.members) == 2
    assert loaded["members"] == 2 and len(loaded["history"]) == 2
    # The first member is the single model of the same seed; the second differs.
    one = model_from_checkpoint(single)
    ex = Explainer(tmp_path / "e")
    frames = [load_rgb(p) for p in sorted((data / "images").rglob("*.jpg"))[:3]]
    qs = ["Why is the car doing this?"] * 3
    with one_torch_thread():
        pooled, grid = ex._encode(frames)
        batch = ex.inputs(pooled, grid, grid, qs)
        with torch.no_grad():
            p_single = torch.softmax(one(batch), 1)
            p0, p1 = (torch.softmax(m(batch), 1) for m in model.members)
            p_ens = torch.softmax(model(batch) / 1.0, 1)
        probs = ex.probabilities(frames, qs, frames)
    assert torch.allclose(p0, p_single, atol=1e-5)
    assert not torch.allclose(p0, p1, atol=1e-3)
    assert torch.allclose(p_ens, (p0 + p1) / 2, atol=1e-5)
    expected = torch.softmax(torch.log((p0 + p1) / 2) / ck["temperature"], 1).numpy()
    assert np.allclose(probs, expected, atol=1e-5)


def test_training_can_start_from_a_checkpoint(checkpoint, own_dataset, tmp_path):
    import dataclasses

    from whydrive.vqa.checkpoint import model_from_checkpoint

    _, start = load_checkpoint(checkpoint)
    with one_torch_thread():
        # No epoch of training at all: the model is the checkpoint's, weight for weight.
        same = train_vqa(own_dataset, "", small_strong(),
                         small_training(epochs=0, init=str(checkpoint)), progress=False,
                         save=False)
        tuned = train_vqa(own_dataset, tmp_path / "tuned", small_strong(),
                          small_training(epochs=1, init=str(checkpoint)), progress=False)
        fresh = train_vqa(own_dataset, "", small_strong(), small_training(epochs=1),
                          progress=False, save=False)
    for k, v in start["state_dict"].items():
        assert torch.equal(same["state_dict"][k], v), k
    # Its first epoch starts where the checkpoint's training ended, far below a fresh start;
    # and it keeps the start unless an epoch does better on validation.
    assert tuned["history"][0]["train_loss"] < 0.5 * fresh["history"][0]["train_loss"]
    if tuned["best_epoch"] == -1:
        assert all(torch.equal(tuned["state_dict"][k], v) for k, v in start["state_dict"].items())
    model_from_checkpoint(tuned)
    # Its baselines train from scratch (they are other models than the checkpoint's).
    from whydrive.vqa.evaluate import evaluate_vqa

    with one_torch_thread():
        res = evaluate_vqa(tmp_path / "tuned", own_dataset, "test", None, baselines=True,
                           progress=False)
    assert set(res["baselines"]) >= {"question_only"}
    # Another model config, or other answers, is refused in one sentence.
    other = dataclasses.replace(small_strong(), head_hidden=small_strong().head_hidden + 8)
    with pytest.raises(ValueError, match="model config differs"):
        train_vqa(own_dataset, "", other, small_training(epochs=0, init=str(checkpoint)),
                  progress=False, save=False)
    data = tmp_path / "ds"
    shutil.copytree(own_dataset, data)
    answers = json.loads((data / "answers.json").read_text())
    (data / "answers.json").write_text(json.dumps(answers[::-1]))
    with pytest.raises(ValueError, match="same order"):
        train_vqa(data, "", small_strong(), small_training(epochs=0, init=str(checkpoint)),
                  progress=False, save=False)


def test_checkpoint_from_other_code_is_refused(checkpoint, tmp_path):
    shutil.copytree(checkpoint, tmp_path / "m")
    load_checkpoint(tmp_path / "m")  # the copy loads as it is
    ck = torch.load(tmp_path / "m" / "model.pt", weights_only=False)
    ck["version"] = 99
    torch.save(ck, tmp_path / "m" / "model.pt")
    with pytest.raises(ValueError, match="does not match this code"):
        load_checkpoint(tmp_path / "m")
    ck["version"] = CHECKPOINT_VERSION
    ck["model_config"]["attention_heads"] = 4
    torch.save(ck, tmp_path / "m" / "model.pt")
    with pytest.raises(ValueError, match="unknown field 'attention_heads'"):
        load_checkpoint(tmp_path / "m")


def test_vgg19_loads_a_local_weights_file(tmp_path):
    torch.manual_seed(0)
    a = VGG19Encoder(width_divisor=16)
    path = tmp_path / "vgg19.pth"
    state = a.state_dict()
    state["classifier.6.weight"] = torch.zeros(1000, 256)  # the ImageNet layer is dropped
    torch.save(state, path)
    b = VGG19Encoder(path, width_divisor=16)
    frame = (np.random.default_rng(0).random((120, 160, 3)) * 255).astype(np.uint8)
    pa, ga = a.encode([frame])
    pb, gb = b.encode([frame])
    assert pa.shape == (1, 256) and ga.shape == (1, 32, 7, 7)
    assert torch.allclose(pa, pb) and torch.allclose(ga, gb)
    with pytest.raises(ValueError, match="VGG-19 weights"):
        VGG19Encoder(path, width_divisor=8)


def test_wilson_and_ece_hand_values():
    lo, hi = wilson(80, 100)
    assert lo == pytest.approx(0.7112, abs=1e-3) and hi == pytest.approx(0.8666, abs=1e-3)
    conf = np.array([0.95, 0.95, 0.55, 0.55])
    correct = np.array([1.0, 1.0, 1.0, 0.0])
    ece, _ = expected_calibration_error(conf, correct)
    assert ece == pytest.approx(0.5 * 0.05 + 0.5 * 0.05)


def test_image_swap_gives_a_share_of_the_batch_another_image():
    from whydrive.vqa.train import _swap_images

    torch.manual_seed(0)
    n = 400
    batch = {"pooled": torch.arange(n, dtype=torch.float32).unsqueeze(1),
             "grid": torch.arange(n, dtype=torch.float32).view(n, 1, 1, 1).repeat(1, 2, 3, 4),
             "target": torch.zeros(n, dtype=torch.long)}
    _swap_images(batch, 0.5)
    moved = batch["pooled"][:, 0] != torch.arange(n)
    assert 0.35 < moved.float().mean() < 0.6  # half chosen, a few swapped onto themselves
    # The grid moves with its pooled vector, and every image still comes from the batch.
    assert torch.equal(batch["grid"][:, 0, 0, 0], batch["pooled"][:, 0])
    assert set(batch["pooled"][:, 0].long().tolist()) <= set(range(n))


def test_crossval_folds_hold_out_whole_segments(tmp_path):
    import csv

    from whydrive.vqa.crossval import fold_splits

    fields = ["Question_ID", "Question", "Type", "Answer", "Path", "Category", "Town",
              "Segment", "PremiseTrue"]
    with (tmp_path / "all.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        for cat in ("go_straight", "turn_left"):
            for seg in range(5):
                for frame in range(3):
                    w.writerow({"Question_ID": len(cat) * 100 + seg * 10 + frame,
                                "Question": "q", "Type": "t", "Answer": "a",
                                "Path": f"images/{cat}{seg}_{frame}.jpg", "Category": cat,
                                "Town": "x", "Segment": f"{cat}_seg{seg}", "PremiseTrue": 1})
    names = fold_splits(tmp_path, "all", 5)
    assert len(names) == 5
    tested = []
    for train, test in names:
        tr = list(csv.DictReader((tmp_path / f"{train}.csv").open()))
        te = list(csv.DictReader((tmp_path / f"{test}.csv").open()))
        assert len(tr) == 24 and len(te) == 6
        assert not {r["Segment"] for r in tr} & {r["Segment"] for r in te}
        assert sorted({r["Category"] for r in te}) == ["go_straight", "turn_left"]
        tested += [r["Path"] for r in te]
    assert len(tested) == len(set(tested)) == 30
    with pytest.raises(ValueError, match="fewer than the 6 folds"):
        fold_splits(tmp_path, "all", 6)


def test_crop_top_cuts_the_sky_before_resizing():
    from whydrive.vqa.encoders import make_image_encoder

    frame = np.zeros((480, 640, 3), dtype=np.uint8)
    frame[:192] = 255  # "sky": the top 40 %
    full = make_image_encoder("efficientnet-lite2", (96, 128))
    road = make_image_encoder("efficientnet-lite2", (96, 224), crop_top=0.4)
    assert road.cache_name != full.cache_name
    x_full, x_road = full.preprocess([frame]), road.preprocess([frame])
    assert x_road.shape[-2:] == (96, 224)
    black = full.preprocess([np.zeros_like(frame)])[0, :, 0, 0]
    # Nothing of the cut rows is left; the uncut input still shows them.
    assert torch.allclose(x_road[0], black.view(3, 1, 1).expand_as(x_road[0]))
    assert not torch.allclose(x_full[0, :, 0, 0], black)
    with pytest.raises(ValueError, match="crop_top"):
        make_image_encoder("efficientnet-lite2", (96, 128), crop_top=1.0)
