"""Where the committed artefacts live: the repository's `models/` folder (an editable
install, as `make setup` makes), so that commands work right after set-up without training."""

from __future__ import annotations

from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
MODELS = REPO / "models"
AGENT_DIR = MODELS / "agent-town01"
"""The committed DDPG agent (static towns)."""
TRAFFIC_AGENT_DIR = MODELS / "agent-traffic"
"""The committed DDPG agent in traffic, with its safety shield: the default driver of every
command run with traffic (the static agent is blind to it)."""
VQA_DIR = MODELS / "vqa-town01"
"""The committed explainer: the default `--model` of `vqa ask`, `serve` and `bench vqa`."""
SCENE_VQA_DIR = MODELS / "vqa-scene-town01"
"""The committed scene explainer (questions about traffic): `serve --traffic`'s default."""


def new_top(path: Path) -> Path | None:
    """The outermost of `path` and its parents that does not exist yet (None: it exists):
    what to remove so that a failed command leaves nothing behind."""
    top = None
    for p in (path, *path.parents):
        if p.exists():
            break
        top = p
    return top
