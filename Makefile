# One command for the main job and one for the tests; both set themselves up from a fresh clone.
#   make demo   # virtual environment, pinned torch, artiseg; then the arm demo (writes demo_out/)
#   make test   # the same set-up; then the test suite
# Override the tested torch pin with e.g. `make test TORCH_VERSION=2.5.1`, the interpreter with PYTHON=python3.12,
# the index torch comes from with TORCH_INDEX=https://download.pytorch.org/whl/cpu (a CPU build on Linux).

PYTHON ?= python3
VENV ?= .venv
TORCH_VERSION ?= 2.13.0
TORCH_INDEX ?=
BIN := $(VENV)/bin
STAMP := $(VENV)/.artiseg-installed-torch-$(TORCH_VERSION)

.PHONY: setup demo test bench lint clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet "torch==$(TORCH_VERSION)" $(if $(TORCH_INDEX),--index-url $(TORCH_INDEX))
	$(BIN)/python -m pip install --quiet -e ".[dev,scenes]"
	rm -f $(VENV)/.artiseg-installed-torch-*
	touch $@

setup: $(STAMP)

demo: setup
	$(BIN)/artiseg demo --out demo_out

test: setup
	$(BIN)/python -m pytest -q

bench: setup
	$(BIN)/python scripts/bench.py

lint: setup
	$(BIN)/ruff check artiseg tests scripts
	$(BIN)/ruff format --check artiseg tests scripts

clean:
	rm -rf $(VENV) demo_out .pytest_cache
