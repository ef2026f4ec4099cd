# Everything a fresh machine needs: Python 3.11+ with pip and venv.
#   make demo   set up .venv and run the main job
#   make test   set up .venv and run lint + the whole test suite
# On a machine with an NVIDIA GPU (Linux, driver >= 525; docs/install.md):
#   make demo DEVICE=gpu   set up .venv with the CUDA 12 extra (.[test,cuda]) and run the demo on it
#   make test DEVICE=gpu   the same set-up, then lint + the test suite
#   CUDA=13 picks the CUDA 13 wheels (.[test,cuda13], driver >= 580)
PYTHON ?= python3
VENV ?= .venv
DEVICE ?= cpu
CUDA ?= 12
PY := $(VENV)/bin/python
COMMA := ,

ifeq ($(DEVICE),gpu)
EXTRAS := test,$(if $(filter 13,$(CUDA)),cuda13,cuda)
# two test workers share the card: no one preallocates 75 % of its memory
GPU_ENV := XLA_PYTHON_CLIENT_PREALLOCATE=false
else ifeq ($(DEVICE),cpu)
EXTRAS := test
GPU_ENV :=
else
$(error DEVICE must be cpu or gpu, not '$(DEVICE)')
endif
STAMP := $(VENV)/.installed-$(subst $(COMMA),-,$(EXTRAS))

.PHONY: demo test lint format bench notebooks clean

# uv installs the pinned set in ~30 s where pip takes ~60 s on the 2-core CI machine (parallel
# downloads); pip does it if uv cannot (no wheel, other index). --compile-bytecode as pip does:
# where Python writes no .pyc (PYTHONDONTWRITEBYTECODE=1, set on the CI-like machine) every
# process would compile jax from source, `import dqjax` 4.6 s instead of 1.7 s.
$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	( $(PY) -m pip install -q -c constraints.txt uv \
	  && $(PY) -m uv pip install -q --python $(PY) --compile-bytecode -c constraints.txt \
	     -e ".[$(EXTRAS)]" ) \
	  || $(PY) -m pip install -q -c constraints.txt -e ".[$(EXTRAS)]"
	touch $(STAMP)

demo: $(STAMP)
	$(PY) -m dqjax.demo --device $(DEVICE)

lint: $(STAMP)
	$(PY) -m ruff check dqjax tests benchmarks experiments
	$(PY) -m ruff format --check dqjax tests benchmarks experiments
	$(PY) -m mypy

test: lint
	$(GPU_ENV) $(PY) -m pytest -q -n 2 --dist loadfile --no-loadscope-reorder

format: $(STAMP)
	$(PY) -m ruff format dqjax tests benchmarks experiments
	$(PY) -m ruff check --fix dqjax tests benchmarks experiments

# Execute every notebook in place at full size, keeping its outputs (commit them afterwards)
notebooks: $(STAMP)
	$(PY) notebooks/execute.py

clean:
	rm -rf $(VENV)
