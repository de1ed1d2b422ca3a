# Two entry points: `make demo` (the embedded study) and `make test`.
# Each creates the virtual environment first when it is missing or stale.
#
# The environment is installed from requirements/lock.txt (exact versions of every
# package the extras below need, made by a resolver: `make lock`). `LOCK=0` installs
# from pyproject.toml's ranges instead, taking the newest releases they admit;
# `make test-latest` does that in a separate .venv-latest to show drift before it
# breaks anyone.
PYTHON ?= python3
LOCK ?= 1
VENV ?= $(if $(filter 0,$(LOCK)),.venv-latest,.venv)
PY := $(VENV)/bin/python
LOCKFILE := requirements/lock.txt
EXTRAS := ml,dev,ray,s3,interop,tracking
# pip itself is held to one version so the install behaves the same on every day
PIP_VERSION ?= 26.3.1
PIP_TOOLS_VERSION ?= 7.7.0
# Without the lock: the CPU build of torch first, so pip never pulls a CUDA wheel.
# The lock names torch's CPU build (+cpu). On this project's machines pip finds it on
# disk; elsewhere add PyTorch's CPU wheel index: TORCH_PIP_ARGS="--extra-index-url <url>".
TORCH_SPEC ?= torch==2.13.0
TORCH_PIP_ARGS ?=
STAMP := $(VENV)/.installed

.PHONY: venv test test-slow test-all test-latest demo bench lock clean-venv

venv: $(STAMP)

ifeq ($(LOCK),0)
$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet "pip==$(PIP_VERSION)"
	$(PY) -m pip install --quiet $(TORCH_PIP_ARGS) "$(TORCH_SPEC)"
	$(PY) -m pip install --quiet -e ".[$(EXTRAS)]"
	$(PY) -m pip freeze --exclude-editable > $(VENV)/installed.txt
	touch $(STAMP)
else
$(STAMP): pyproject.toml $(LOCKFILE)
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet "pip==$(PIP_VERSION)"
	$(PY) -m pip install --quiet $(TORCH_PIP_ARGS) -r $(LOCKFILE)
	$(PY) -m pip install --quiet --no-deps --no-build-isolation -e .
	$(PY) -m pip check
	touch $(STAMP)
endif

# Whole test files go to one worker per core, longest first (tests/conftest.py):
# a file's module fixtures are built once, and the suite takes about half the time.
# --no-loadscope-reorder keeps that order: pytest-xdist otherwise hands out the files
# with the most tests first, and the few long end-to-end files came last, one worker idle.
# `make test` leaves out the tests marked slow (the quick demo end to end, DDP against one
# process, kill-and-resume of a whole run, Ray worker deaths, the longest hostile-input training runs),
# which keeps it within the
# 15 minutes CI allows on 2 cores; `make test-slow` runs those, `make test-all` everything.
TEST_WORKERS ?= 2
PYTEST_XDIST := -n $(TEST_WORKERS) --dist loadfile --no-loadscope-reorder
test: $(STAMP)
	$(PY) -m pytest $(PYTEST_XDIST) -m "not slow"

test-slow: $(STAMP)
	$(PY) -m pytest $(PYTEST_XDIST) -m slow

test-all: $(STAMP)
	$(PY) -m pytest $(PYTEST_XDIST)

# The suite against the newest releases pyproject.toml admits (no lock), in a venv
# made anew each time; torch stays the CPU build TORCH_SPEC names.
test-latest:
	rm -rf .venv-latest
	$(MAKE) LOCK=0 test

demo: $(STAMP)
	$(VENV)/bin/hyperdcm-pipe demo

bench: $(STAMP)
	$(PY) benchmarks/bench_store.py

# Refresh the lock on purpose: resolve the extras anew to the newest releases.
# `make lock LOCK_UPGRADE=` only adds what pyproject.toml newly asks for and keeps
# every other pin.
LOCK_UPGRADE ?= --upgrade
lock:
	test -x .venv-lock/bin/pip-compile || ($(PYTHON) -m venv .venv-lock && \
		.venv-lock/bin/pip install --quiet "pip==$(PIP_VERSION)" "pip-tools==$(PIP_TOOLS_VERSION)")
	.venv-lock/bin/pip-compile --quiet $(LOCK_UPGRADE) --strip-extras --allow-unsafe \
		--no-emit-index-url --no-emit-find-links --extra $(subst $(comma), --extra ,$(EXTRAS)) \
		--output-file $(LOCKFILE) pyproject.toml requirements/pins.in

comma := ,

clean-venv:
	rm -rf .venv .venv-latest .venv-lock
