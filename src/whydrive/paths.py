"""Where the committed artefacts live: the repository's `models/` folder (an editable
install, as `make setup` makes), so that commands work right after set-up without training."""

from __future__ import annotations

from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
MODELS = REPO / "models"
AGENT_DIR = MODELS / "agent-town01"
"""The committed DDPG agent (static towns)."""
VQA_DIR = MODELS / "vqa-town01"
"""The committed explainer: the default `--model` of `vqa ask`, `serve` and `bench vqa`."""
SCENE_VQA_DIR = MODELS / "vqa-scene-town01"
"""The committed scene explainer (questions about traffic): `serve --traffic`'s default."""
