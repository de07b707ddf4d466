# rigcal: the one front door.  `make demo` and `make test` set everything up
# first (Debian packages, .venv/, the native build) and are idempotent.
SHELL := /bin/bash
VENV := .venv
PYTHON := $(VENV)/bin/python
export PIP_CONSTRAINT := $(CURDIR)/constraints.txt

NATIVE_SOURCES := CMakeLists.txt pyproject.toml \
  $(shell find calib targets rig recon \( -name '*.cc' -o -name '*.h' -o -name CMakeLists.txt \) 2>/dev/null)
SYSTEM_STAMP := $(VENV)/.stamp-system
VENV_STAMP := $(VENV)/.stamp-venv
# The native build's instruction set: the portable baseline unless RIGCAL_NATIVE_ARCH=ON;
# one stamp per choice, so switching it rebuilds.
export RIGCAL_NATIVE_ARCH ?= OFF
BUILD_STAMP := $(VENV)/.stamp-build-$(RIGCAL_NATIVE_ARCH)

.PHONY: setup test test-slow demo bench clean help
help:
	@echo "make demo   - set up, then run a complete lab session on a synthetic rig"
	@echo "make test   - set up, then run the test suite (all but the slow tests)"
	@echo "make test-slow - set up, then run the slow tests (end to end, real data, docs pages)"
	@echo "make bench  - set up, then time rigcal against mrcal and OpenCV"
	@echo "make setup  - only install/build (Debian packages, .venv, native core)"

setup: $(BUILD_STAMP)

$(SYSTEM_STAMP): scripts/setup.sh
	scripts/setup.sh system
	@mkdir -p $(VENV) && touch $@

$(VENV_STAMP): $(SYSTEM_STAMP) constraints.txt
	scripts/setup.sh venv
	@touch $@

# flock: several shells (or developers' helpers) may build at once.
$(BUILD_STAMP): $(VENV_STAMP) $(NATIVE_SOURCES)
	flock $(VENV)/.build.lock scripts/setup.sh build
	@rm -f $(VENV)/.stamp-build*
	@touch $@

# pytest's exit code 5 (no tests collected) is a failure: a suite that ran nothing passed nothing.
# One OpenBLAS thread per test worker: -n auto already runs a worker per core, and idle BLAS
# threads spinning beside them cost a fifth of the suite's time (its thread count only).
# $(1): the tests' marker expression.
define run_tests
	@OPENBLAS_NUM_THREADS=1 $(PYTHON) -m pytest -q -n auto -m "$(1)" --durations=10; status=$$?; \
	if [ $$status -eq 5 ]; then echo "make $@: pytest collected no tests" >&2; exit 1; fi; \
	exit $$status
endef

# `make test`: every test but those marked slow (the end-to-end runs on real data, the docs
# pages, the renders; 45 % of the suite's time on 4 % of its tests), in about 3 minutes on 2
# cores; `make test-slow` runs those; CI (.ci/run) runs both.
test: setup
	$(call run_tests,not slow)

test-slow: setup
	$(call run_tests,slow)

demo: setup
	scripts/demo.sh

bench: setup
	$(PYTHON) -m bench

clean:
	rm -rf build $(VENV)
