# Two commands do all the set-up on a fresh clone:  `make demo`  and  `make test`.
# Both create .venv on first use. On the build machines `pip install torch==2.13.0` takes a local CPU wheel;
# elsewhere set TORCH_SPEC (e.g. TORCH_SPEC="torch --index-url https://download.pytorch.org/whl/cpu").
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
TORCH_SPEC ?= torch==2.13.0
STAMP := $(VENV)/.installed

.PHONY: setup demo test test-quick test-reversed bench gpu-check gpu-wheels clean-venv

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -c "import torch" 2>/dev/null || $(BIN)/pip install -q $(TORCH_SPEC)
	$(BIN)/pip install -q -e ".[dev,open3d]"
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(BIN)/pdm demo --out runs/demo
	@echo "pdm is installed in $(VENV): run 'source $(VENV)/bin/activate' to use the README's pdm commands (or call $(BIN)/pdm)"

# The whole suite, one pytest-xdist worker per core (TEST_WORKERS=0: one process); each test file runs in one
# worker (--dist loadfile), so a file's module fixtures are built once.
TEST_WORKERS ?= auto
test: $(STAMP)
	$(BIN)/python -m pytest -n $(TEST_WORKERS) --dist loadfile

# The quick lane: everything but the tests marked slow (whole pipelines, worker processes, the wheel).
test-quick: $(STAMP)
	$(BIN)/python -m pytest -n $(TEST_WORKERS) --dist loadfile -m "not slow"

# The whole suite last test first (tests/conftest.py's --reverse-order): a test that passes only after
# another has run fails here. Add `-m "not slow"` through PYTEST_ARGS for the quick lane reversed.
test-reversed: $(STAMP)
	$(BIN)/python -m pytest -p no:randomly --reverse-order $(PYTEST_ARGS)

# The micro-benchmarks (bench/*.py) and two quick experiment drivers (bench/experiments/), each in quick mode
# (< 10 min on 2 shared CPU cores; full sizes: see docs/benchmarks.md).
# One torch thread unless OMP_NUM_THREADS is set: on a shared 2-core machine 2 threads oversubscribe.
bench: $(STAMP)
	export OMP_NUM_THREADS=$${OMP_NUM_THREADS:-1}; set -e; \
	for script in ops opcount cpu_call data model flops train cpu_step sampling bench_eval_viz \
	              experiments.learn experiments.identification_headroom; do \
	  echo "== python -m bench.$$script --quick"; $(BIN)/python -m bench.$$script --quick; \
	done

# The one prepared GPU check, on the GPU machine (no venv, no registry: its python with a CUDA torch): CUDA tests,
# timm's ViT, fused vs pure scan, PDM-B step, DDPM-1000 + DWS / DDIM-50, pdm train killed + resumed -> sample ->
# eval; <= 8 min; refuses without CUDA (exit 2). Report: runs/gpu-check/gpu-check.{json,md}.
# First, where the registry is reachable: `make gpu-wheels` (the few wheels it lacks, into gpu-wheels/).
gpu-check:
	bash bench/release/gpu_machine.sh

gpu-wheels:
	bash bench/release/gpu_wheels.sh

clean-venv:
	rm -rf $(VENV)
