# Two commands do all the set-up on a fresh machine: `make demo` and `make test`.
# Both create .venv, install the pinned CPU torch wheel before anything that depends on torch
# (an unpinned torch would pull a multi-GB CUDA build), then the package itself.
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
export NUMBA_THREADING_LAYER ?= workqueue

.PHONY: setup demo test bench clean

$(STAMP): pyproject.toml
	@# open3d needs libusb at import time; install it when the system lacks it.
	@ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0' || { \
	  echo "installing Debian package libusb-1.0-0 (needed by open3d)"; \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -qq && $$SUDO apt-get install -y -qq libusb-1.0-0; }
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[test]'
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/xmodal-demo --out demo_out

test: $(STAMP)
	$(PY) -m pytest -q -n 2 --dist loadfile

bench: $(STAMP)
	for b in benchmarks/bench_*.py; do $(PY) $$b || exit 1; done

clean:
	rm -rf $(VENV) demo_out .pytest_cache
