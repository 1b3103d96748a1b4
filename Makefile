# One-command setup on a fresh Debian machine: system packages (only when missing),
# a virtual environment in .venv, the package in editable mode. Idempotent.
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
DEB_PACKAGES := libosmesa6 libusb-1.0-0 libegl1 libgl1 libgl1-mesa-dri
# the tests open `trustloc inspect`'s site in Debian's chromium (driven by playwright, which
# downloads no browser of its own)
DEB_TEST_PACKAGES := chromium
STAMP := $(VENV)/.trustloc-installed

.PHONY: setup system-deps test-deps install-debs demo test lint bench clean

setup: $(STAMP)

system-deps:
	@$(MAKE) --no-print-directory install-debs DEBS="$(DEB_PACKAGES)"

test-deps:
	@$(MAKE) --no-print-directory install-debs DEBS="$(DEB_TEST_PACKAGES)"

install-debs:
	@missing=""; for p in $(DEBS); do \
	  dpkg-query -W -f='$${Status}' $$p 2>/dev/null | grep -q "install ok installed" || missing="$$missing $$p"; \
	done; \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages:$$missing"; \
	  SUDO=""; [ "$$(id -u)" = 0 ] || SUDO=sudo; \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $$missing; \
	fi

$(STAMP): pyproject.toml | system-deps
	@test -x $(PY) || python3 -m venv $(VENV)
	$(PIP) install -q --upgrade pip
	$(PIP) install -q -e '.[dev]'
	$(PIP) install -q --no-deps 'pyrender==0.1.45'
	@touch $(STAMP)

demo: setup
	$(VENV)/bin/trustloc demo

# Two pytest workers, one thread each: the tests are many small runs, so two processes keep
# both cores busy, while BLAS/OpenMP threads per worker would only fight over them (measured
# before the suite was made faster: 6 min 06 s in one process, 7 min 13 s with two threaded
# workers, 4 min 12 s like this). Whole modules go to a worker as it comes free, in the order
# of tests/conftest.py's MODULE_ORDER (longest first): 2 min 56 s, against 3 min 06 s when
# tests were stolen one by one (`--dist worksteal`) in the same hour (2 min 36 s from a clean
# clone after the tests shared more of their runs; 2 min 43 s–3 min 01 s in other runs of
# the same hour: the machine's speed drifts).
TEST_THREADS := OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1
test: setup test-deps
	$(VENV)/bin/ruff check .
	$(TEST_THREADS) $(VENV)/bin/python -m pytest -q -n 2 --dist loadfile --no-loadscope-reorder

lint: setup
	$(VENV)/bin/ruff check .

bench: setup
	$(PY) scripts/bench_render.py

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
