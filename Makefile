# fitngp: `make demo` sets everything up and runs the simulated job; `make test` sets up and runs the
# fast checks (ruff, the import layering, types, dead code, the tests not marked slow); `make test-all` adds
# the slow ones (field training, whole jobs).
PYTHON ?= python3
VENV   ?= .venv
BIN     = $(VENV)/bin
STAMP   = $(VENV)/.fitngp-installed

.PHONY: setup demo test test-all test-slow lint deadcode clean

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

test: lint
	$(BIN)/python -m pytest -q -m "not slow"

# the tests marked slow: they train fields or run whole jobs (minutes on 2 cores)
test-slow: $(STAMP)
	$(BIN)/python -m pytest -q -m slow

test-all: lint
	$(BIN)/python -m pytest -q

# ruff, the layering contracts of docs/architecture.md (pyproject's [tool.importlinter]), the type
# checker (pyproject's [tool.mypy]) and dead code
lint: $(STAMP)
	$(BIN)/python -m ruff check fitngp tests
	$(BIN)/lint-imports
	$(BIN)/mypy
	$(MAKE) --no-print-directory deadcode

# vulture reads fitngp/, tests/ and bench/ (a use anywhere counts) and reports what fitngp/ never uses;
# vulture_whitelist.py names what frameworks, formats and protocols use
deadcode: $(STAMP)
	@out=$$(mktemp); $(BIN)/vulture fitngp tests bench vulture_whitelist.py --min-confidence 60 \
	    --ignore-names "on_*,action_*" --exclude tests/__snapshots__ > $$out; rc=$$?; \
	if [ $$rc -ne 0 ] && [ $$rc -ne 3 ]; then cat $$out; rm -f $$out; echo "vulture failed ($$rc)"; exit $$rc; fi; \
	if grep '^fitngp/' $$out; then rm -f $$out; echo "dead code: delete it, or name its user in vulture_whitelist.py"; exit 1; fi; \
	rm -f $$out; echo "vulture: no dead code in fitngp/"
