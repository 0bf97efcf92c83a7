# Two commands do all the set-up on a fresh machine: `make demo` and `make test`.
# Both create .venv, install torch before anything that depends on it, then the package with
# its optional features (train, synth, faiss, dask, mamba) and the test tools.
#
# PYTHON is the interpreter that makes .venv (3.11 or newer), e.g. make test PYTHON=python3.12.
#
# Which torch: TORCH_SPEC is the requirement and TORCH_INDEX the package index it comes from.
# The default (torch==2.13.0 from the default index) is the CPU build wherever that index serves
# it under this name; where the default index would give the multi-GB CUDA build instead, name
# the CPU index, e.g.
#   make test TORCH_INDEX=https://download.pytorch.org/whl/cpu
# or choose another build: make test TORCH_SPEC='torch==2.13.0' TORCH_INDEX=https://download.pytorch.org/whl/cu128
PYTHON      ?= python3
VENV        ?= .venv
PY          := $(VENV)/bin/python
STAMP       := $(VENV)/.installed
TEST_STAMP  := $(VENV)/.installed-test
TORCH_SPEC  ?= torch==2.13.0
TORCH_INDEX ?=
# The optional features every command may use (pyproject.toml: train = torch and the model, synth =
# open3d, ...); the test tools (pytest, ruff, triton for the interpreter tests of the GPU scan,
# xarray, mypy, ...) come on top for `make test` and `make lint` only, so that `make demo` does not
# unpack them. EXTRAS= (empty) installs the light package: prep, info and export alone.
EXTRAS      ?= train,synth,faiss,dask,mamba
TEST_EXTRAS ?= test
# What `make lint` type-checks (mypy, configured in pyproject.toml): one word per module or package.
TYPED       := kitti_xmodal/config.py kitti_xmodal/store kitti_xmodal/readers kitti_xmodal/data
export NUMBA_THREADING_LAYER ?= workqueue

TORCH_INDEX_ARG := $(if $(strip $(TORCH_INDEX)),--index-url $(TORCH_INDEX),)
# torch first (from its own index) and libusb only when an extra that needs them is installed.
COMMA           := ,
EXTRA_LIST      := $(subst $(COMMA), ,$(EXTRAS))
NEEDS_TORCH     := $(filter train mamba all,$(EXTRA_LIST))
NEEDS_OPEN3D    := $(filter synth all,$(EXTRA_LIST))
SPACE           := $(subst ,, )
WITH_TESTS      := $(subst $(SPACE),$(COMMA),$(strip $(EXTRA_LIST) $(subst $(COMMA), ,$(TEST_EXTRAS))))
# --no-compile: byte-compiling every installed module (torch has thousands) took over a minute
# of the set-up; Python compiles the few modules a command imports on first use instead.

.PHONY: setup demo test lint bench clean

$(STAMP): pyproject.toml
	@# open3d (the synth extra) needs libusb at import time; install it when the system lacks it.
	@[ -z "$(NEEDS_OPEN3D)" ] || ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0' || { \
	  echo "installing Debian package libusb-1.0-0 (needed by open3d)"; \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -qq && $$SUDO apt-get install -y -qq libusb-1.0-0; }
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -c 'import sys; sys.exit(sys.version_info < (3, 11) and "kitti-xmodal needs Python 3.11 or newer (zarr 3, tomllib)")'
	$(PY) -m pip install -q --no-compile --upgrade pip
	$(if $(NEEDS_TORCH),$(PY) -m pip install -q --no-compile $(TORCH_INDEX_ARG) '$(TORCH_SPEC)')
	$(PY) -m pip install -q --no-compile -e '.$(if $(strip $(EXTRAS)),[$(EXTRAS)])'
	touch $(STAMP)

$(TEST_STAMP): $(STAMP)
	$(PY) -m pip install -q --no-compile -e '.[$(WITH_TESTS)]'
	touch $(TEST_STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/xmodal-demo --out demo_out

test: $(TEST_STAMP)
	$(PY) -m pytest -q -n 2 --dist loadfile --durations=20

# The same ruff checks run on every commit after `pre-commit install` (.pre-commit-config.yaml).
lint: $(TEST_STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(PY) -m mypy $(TYPED)

bench: $(TEST_STAMP)
	for b in benchmarks/bench_*.py; do $(PY) $$b || exit 1; done

clean:
	rm -rf $(VENV) demo_out .pytest_cache
