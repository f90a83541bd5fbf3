# fitngp: `make demo` sets everything up and runs the simulated job; `make test` sets up and tests.
PYTHON ?= python3
VENV   ?= .venv
BIN     = $(VENV)/bin
STAMP   = $(VENV)/.fitngp-installed

.PHONY: setup demo test lint bench clean

# The venv sees the system's packages, so a torch the user already has (e.g. a CUDA build) is
# kept; only when no torch imports do we install the CPU build 2.13.0 (pip finds it on disk here).
$(STAMP): pyproject.toml
	$(PYTHON) -m venv --system-site-packages $(VENV)
	$(BIN)/python -c "import torch" 2>/dev/null || $(BIN)/pip install "torch==2.13.0"
	$(BIN)/pip install -e ".[dev]"
	touch $(STAMP)

setup: $(STAMP)

# the integrator's step (calibrate the simulated cell, ~10 s), then the operator's job with it
demo: $(STAMP)
	$(BIN)/fitngp calibrate --headless --sim --out runs/calibration
	$(BIN)/fitngp run --headless --sim --config config/demo.yaml

test: $(STAMP)
	$(BIN)/ruff check fitngp tests
	$(BIN)/python -m pytest -q

lint: $(STAMP)
	$(BIN)/ruff check fitngp tests

clean:
	rm -rf $(VENV) runs .pytest_cache
