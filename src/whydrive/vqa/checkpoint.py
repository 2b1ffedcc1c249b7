"""VQA checkpoints: the self-describing `model.pt` that `vqa train` writes (weights, both
configs, vocabulary, answers, temperature, format version, seed and dataset), and loading
one back. Anything that does not match this code (format, version, config fields, tensor
shapes) is refused in one sentence.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from whydrive.config import from_dict
from whydrive.vqa.data import Vocabulary
from whydrive.vqa.encoders import SentenceEmbeddings
from whydrive.vqa.models import ModelConfig, PaperVQA, StrongVQA

CHECKPOINT_FORMAT = "whydrive.vqa"
CHECKPOINT_VERSION = 2
"""2: the previous frame is 0.1 s earlier (was 3 frames), `prev_offset` gone."""
CHECKPOINT_FILE = "model.pt"


class Ensemble(nn.Module):
    """Members of one architecture; the output is the log of their mean probabilities, so a
    caller's `softmax(model(batch) / T)` is the (temperature-scaled) averaged answer."""

    def __init__(self, members: list[nn.Module]) -> None:
        super().__init__()
        self.members = nn.ModuleList(members)
        self.cfg = members[0].cfg

    def forward(self, batch: dict) -> torch.Tensor:
        p = torch.stack([torch.softmax(m(batch), dim=1) for m in self.members]).mean(0)
        return torch.log(p.clamp_min(1e-12))

    def outputs(self, batch: dict) -> dict[str, torch.Tensor]:
        """The members' mean: answer probabilities (as `forward`), attention weights,
        pointer heat maps (the log of the mean of their softmaxes), boxes and objectness
        logits (means)."""
        outs = [m.outputs(batch) for m in self.members]
        p = torch.stack([torch.softmax(o["logits"], dim=1) for o in outs]).mean(0)
        res = {"logits": torch.log(p.clamp_min(1e-12))}
        if "attention" in outs[0]:
            res["attention"] = torch.stack([o["attention"] for o in outs]).mean(0)
        if "ground" in outs[0]:
            heat = torch.stack([torch.softmax(o["ground"], dim=1) for o in outs]).mean(0)
            res["ground"] = torch.log(heat.clamp_min(1e-12))
            res["box"] = torch.stack([o["box"] for o in outs]).mean(0)
            res["objectness"] = torch.stack([o["objectness"] for o in outs]).mean(0)
        return res


def build_model(cfg: ModelConfig, channels: int, grid_hw: tuple[int, int], vocab: Vocabulary,
                n_answers: int) -> nn.Module:
    if cfg.kind == "paper":
        return PaperVQA(cfg, channels, len(vocab.tokens), n_answers)
    return StrongVQA(cfg, channels, grid_hw, SentenceEmbeddings.dim, n_answers)



def load_checkpoint(path: str | Path) -> tuple[nn.Module, dict]:
    """The model and its checkpoint dict, from a directory or a model.pt file. Anything that
    is not a whydrive VQA checkpoint of this version raises ValueError in one sentence."""
    path = Path(path)
    file = path / CHECKPOINT_FILE if path.is_dir() else path
    expected = f"expected a directory written by `whydrive vqa train` (holding {CHECKPOINT_FILE})"
    if not file.exists():
        raise ValueError(f"{path}: no VQA checkpoint ({CHECKPOINT_FILE}); {expected}")
    if file.is_dir():
        raise ValueError(f"{file}: is a directory, not a VQA checkpoint file; {expected}")
    if file.stat().st_size == 0:
        raise ValueError(f"{file}: the file is empty, not a VQA checkpoint; {expected}")
    try:
        ckpt = torch.load(file, map_location="cpu", weights_only=False)
    except Exception as e:  # torch raises UnpicklingError, RuntimeError, EOFError, ... here
        reason = (str(e).splitlines() or [type(e).__name__])[0].strip().split(". ")[0][:120]
        raise ValueError(f"{file}: not a readable PyTorch checkpoint ({reason}); "
                         f"{expected}") from None
    return model_from_checkpoint(ckpt, str(file)), ckpt


def model_from_checkpoint(ckpt: dict, where: str = "checkpoint") -> nn.Module:
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        got = (f"field 'format' is {ckpt.get('format')!r}" if isinstance(ckpt, dict)
               else f"it holds a {type(ckpt).__name__}")
        raise ValueError(f"{where}: not a whydrive VQA checkpoint ({got}, expected "
                         f"{CHECKPOINT_FORMAT!r})")
    if ckpt.get("version") != CHECKPOINT_VERSION:
        raise ValueError(f"{where}: checkpoint version {ckpt.get('version')!r} does not match "
                         f"this code (version {CHECKPOINT_VERSION}); retrain it")
    # The fields every checkpoint of this version holds, with their types.
    fields = {"model_config": dict, "vocab": list, "answers": list, "image_channels": int,
              "grid_hw": list, "state_dict": dict, "temperature": (int, float)}
    for key, kind in fields.items():
        value = ckpt.get(key)
        if not isinstance(value, kind) or isinstance(value, bool):
            got = "missing" if key not in ckpt else f"a {type(value).__name__}"
            raise ValueError(f"{where}: field {key!r} is {got}, expected "
                             f"{getattr(kind, '__name__', 'a number')}; the checkpoint is "
                             f"damaged, retrain it")
    if not ckpt["answers"] or len(ckpt["grid_hw"]) != 2:
        raise ValueError(f"{where}: fields 'answers' and 'grid_hw' must be a non-empty list and "
                         f"[h, w]; the checkpoint is damaged, retrain it")
    mcfg = from_dict(ModelConfig, ckpt["model_config"], where=f"{where}: model_config")
    if mcfg.kind not in ("paper", "strong"):
        raise ValueError(f"{where}: model_config.kind is {mcfg.kind!r}, expected paper or strong")
    if mcfg.vgg_weights and not Path(mcfg.vgg_weights).is_file():
        raise ValueError(f"{where}: model_config.vgg_weights names {mcfg.vgg_weights}, which "
                         f"is not there; the VGG-19 weights must stay where they were at "
                         f"training")
    vocab = Vocabulary.from_tokens(ckpt["vocab"])
    try:
        members = [build_model(mcfg, ckpt["image_channels"], tuple(ckpt["grid_hw"]), vocab,
                               len(ckpt["answers"])) for _ in range(int(ckpt.get("members", 1)))]
    except (TypeError, ValueError, RuntimeError) as e:
        raise ValueError(f"{where}: model_config cannot build a {mcfg.kind} model "
                         f"({str(e).splitlines()[0] if str(e) else type(e).__name__})") from None
    if not members:
        raise ValueError(f"{where}: field 'members' is {ckpt.get('members')!r}, expected at "
                         f"least 1")
    model = members[0] if len(members) == 1 else Ensemble(members)
    try:
        model.load_state_dict(ckpt["state_dict"])
    except (RuntimeError, TypeError, AttributeError) as e:
        first = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise ValueError(f"{where}: weights do not match this code's {mcfg.kind} model "
                         f"({first})") from None
    return model.eval()
