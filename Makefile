# `make demo` and `make test` do all set-up on a fresh machine (see README.md).
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.whydrive-setup
DEBS   := libegl1 libegl-mesa0 libgl1-mesa-dri chromium chromium-driver

.PHONY: setup demo test lint clean

setup: $(STAMP)

$(STAMP): pyproject.toml scripts/setup_system.sh Makefile models/vqa-town01/model.pt \
          models/vqa-scene-town01/model.pt
	bash scripts/setup_system.sh $(DEBS)
	test -x $(PY) || python3.11 -m venv $(VENV) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	# torch first, pinned to the CPU build on disk, so no dependency pulls a CUDA build.
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[dev]'
	# Export the committed explainers' image encoders to ONNX now (into ~/.cache/whydrive), so
	# that `whydrive serve` and `whydrive vqa ask` answer at once afterwards.
	$(PY) -c "from whydrive.paths import VQA_DIR, SCENE_VQA_DIR; from whydrive.vqa.explainer import Explainer; Explainer(VQA_DIR); Explainer(SCENE_VQA_DIR)"
	touch $(STAMP)

demo: setup
	$(VENV)/bin/whydrive demo

test: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/pytest -q

lint: setup
	$(VENV)/bin/ruff check .

clean:
	rm -rf $(VENV) runs out
