# Two entry points: `make demo` (the embedded study) and `make test`.
# Each creates the virtual environment first when it is missing or stale.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
# The CPU build of torch. On this project's machines pip finds it on disk; elsewhere
# add the CPU wheel index of PyTorch with TORCH_PIP_ARGS="--index-url <url>".
TORCH_SPEC ?= torch==2.13.0
TORCH_PIP_ARGS ?=
STAMP := $(VENV)/.installed

.PHONY: venv test demo bench clean-venv

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet $(TORCH_PIP_ARGS) "$(TORCH_SPEC)"
	$(PY) -m pip install --quiet -e ".[ml,dev,ray,s3]"
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest

demo: $(STAMP)
	$(VENV)/bin/hyperdcm-pipe demo

bench: $(STAMP)
	$(PY) benchmarks/bench_store.py

clean-venv:
	rm -rf $(VENV)
