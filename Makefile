# One command for the main job and one for the tests; both set themselves up from a fresh clone.
#   make demo   # virtual environment, pinned torch, artiseg; then the arm demo (writes demo_out/)
#   make test   # the same set-up; then the test suite, and its numerical tests again under each CPU kernel set
#   (make test-fast: the suite without the tests marked slow)
# Override the tested torch pin with e.g. `make test TORCH_VERSION=2.5.1`, the interpreter with PYTHON=python3.12,
# the index torch comes from with TORCH_INDEX=https://download.pytorch.org/whl/cpu (a CPU build on Linux).

PYTHON ?= python3
VENV ?= .venv
TORCH_VERSION ?= 2.13.0
TORCH_INDEX ?=
BIN := $(VENV)/bin
STAMP := $(VENV)/.artiseg-installed-torch-$(TORCH_VERSION)

# The numerical tests, run again under each SIMD kernel set torch can pick on this CPU and on one thread: float32
# results differ with the kernels, and the suite must hold on any CPU (the tolerances come from the float32 error of
# what is compared). avx2 and avx512 only where the CPU has them.
# (tests/test_properties.py, whole fits of random scenes, runs once, in the suite: half the time of these again.)
NUMERICAL := tests/test_grid.py tests/test_distance.py tests/test_warp.py tests/test_likelihood.py tests/test_mrf.py \
	tests/test_mstep.py tests/test_start.py tests/test_fit.py tests/test_metrics.py tests/test_kinematics.py \
	tests/test_articulate.py tests/test_confidence.py tests/test_refine.py tests/test_moves.py tests/test_memory.py
# pytest-xdist: one worker a core (CI has 2), each file on one worker (module fixtures are fitted once)
PARALLEL ?= -n 2 --dist loadfile
CAPABILITIES := default $(shell grep -qw avx2 /proc/cpuinfo 2>/dev/null && echo avx2) \
	$(shell grep -qw avx512f /proc/cpuinfo 2>/dev/null && echo avx512)

.PHONY: setup demo test test-fast test-cpus bench lint clean

# pip byte-compiles what it installs one file at a time (torch alone: 40 of its 60 s); compileall does it on every
# core. The byte code is kept: every test process imports torch from it.
$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet --no-compile "torch==$(TORCH_VERSION)" $(if $(TORCH_INDEX),--index-url $(TORCH_INDEX))
	$(BIN)/python -m pip install --quiet --no-compile -e ".[dev,scenes]"
	$(BIN)/python -m compileall -q -j 0 $$($(BIN)/python -c "import sysconfig; print(sysconfig.get_paths()['purelib'])") \
		> /dev/null || true
	rm -f $(VENV)/.artiseg-installed-torch-*
	touch $@

setup: $(STAMP)

demo: setup
	$(BIN)/artiseg demo --out demo_out

test: setup
	$(BIN)/python -m pytest -q $(PARALLEL)
	$(MAKE) --no-print-directory test-cpus SKIP_CAPABILITY=$$($(BIN)/python -c "import torch; \
		print(torch.backends.cpu.get_cpu_capability().lower())")

test-fast: setup
	$(BIN)/python -m pytest -q $(PARALLEL) -m "not slow"

# SKIP_CAPABILITY: the kernel set the suite just ran with (make test), not run twice. The suite and these reruns
# run one torch thread a worker (PARALLEL); the unit-level numerical tests run once more on 2 threads (the
# reductions' other order), so every kernel set and both thread counts run.
UNIT := tests/test_grid.py tests/test_distance.py tests/test_warp.py tests/test_likelihood.py tests/test_mrf.py \
	tests/test_mstep.py tests/test_metrics.py tests/test_moves.py
test-cpus: setup
	@set -e; for cap in $(CAPABILITIES); do \
		if [ "$$cap" = "$(SKIP_CAPABILITY)" ]; then echo "== ATEN_CPU_CAPABILITY=$$cap: the suite above ran with it"; continue; fi; \
		echo "== numerical tests with ATEN_CPU_CAPABILITY=$$cap"; \
		ATEN_CPU_CAPABILITY=$$cap $(BIN)/python -m pytest -q -p no:cacheprovider $(PARALLEL) -m "not slow" $(NUMERICAL); \
	done; \
	echo "== unit-level numerical tests on 2 threads"; \
	$(BIN)/python -m pytest -q -p no:cacheprovider -m "not slow" $(UNIT)

bench: setup
	$(BIN)/python scripts/bench.py

lint: setup
	$(BIN)/ruff check artiseg tests scripts
	$(BIN)/ruff format --check artiseg tests scripts

clean:
	rm -rf $(VENV) demo_out .pytest_cache
