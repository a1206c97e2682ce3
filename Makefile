# One-command entry points. Each target creates/updates the virtual environment first, so
# `make run` and `make test` work on a fresh machine.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# The shipped model's ONNX export (derived from its checkpoints, not committed): the console
# runs the learned policy on ONNX Runtime with it, without importing torch.
MODEL := models/ultrahit-cpu

.PHONY: setup onnx run lint test test-slow bench clean

# --no-cache-dir: torch's CUDA build pulls ~4 GB of wheels; a cached copy beside the installed
# one would double what a fresh machine needs on disk.
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --no-cache-dir --upgrade pip
	$(BIN)/pip install --quiet --no-cache-dir -e '.[dev]'
	$(BIN)/ultrahit warm
	touch $(STAMP)

# Re-exported whenever the checkpoints differ from what the export recorded (a quick check).
onnx: $(STAMP)
	$(BIN)/ultrahit export-onnx $(MODEL) --check || $(BIN)/ultrahit export-onnx $(MODEL)

setup: $(STAMP) onnx

# The main job: the console on the standard simulated subject.
run: $(STAMP) onnx
	$(BIN)/ultrahit serve --subject standard

# Static checks (ruff: pyflakes, pycodestyle, import order, bugbear); part of `make test`.
lint: $(STAMP)
	$(BIN)/ruff check .

test: $(STAMP) onnx lint
	bash scripts/install_test_deps.sh
	$(BIN)/pytest -q --durations=25

# Long tests (calibration sweeps, long scans); not part of CI's default suite.
test-slow: $(STAMP)
	bash scripts/install_test_deps.sh
	$(BIN)/pytest -q -m slow

bench: $(STAMP)
	for b in bench/bench_*.py; do $(BIN)/python $$b || exit 1; done

clean:
	rm -rf $(VENV) outputs .pytest_cache
