# The two set-up commands of the README. Both create .venv on first use and install exactly
# the locked set (requirements/dev.lock, hashes checked), then BeaconLoc itself without
# resolving anything again.
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
LOCK := requirements/dev.lock
RUNTIME_LOCK := requirements/runtime.lock
# The lock is resolved for CPython 3.11 on Linux x86_64 (the machines this runs on).
LOCK_FLAGS := --generate-hashes --python-version 3.11 --python-platform x86_64-manylinux_2_28 \
  --custom-compile-command 'make lock' --quiet
LATEST := .venv-latest

.PHONY: demo reproduce test test-loaded test-latest lint typecheck unit bench lock clean

$(STAMP): $(LOCK) pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --require-hashes --no-deps -r $(LOCK)
	$(BIN)/python -m pip install --quiet --no-deps --no-build-isolation --no-index -e .
	$(BIN)/python -m pip check
	touch $(STAMP)

## make demo: the live stack (router, server, three robots); Ctrl-C stops it
demo: $(STAMP)
	$(BIN)/beaconloc demo

## make reproduce: the paper's experiments (Table 2, Figs. 11, 13, 14) into results/
reproduce: $(STAMP)
	$(BIN)/beaconloc reproduce --out results

## make test: lint, format check, type check, then the whole test suite
test: $(STAMP) lint typecheck unit

## make test-loaded: make test three times in a row beside two CPU-bound processes
test-loaded: $(STAMP)
	scripts/test_under_load.sh --make --runs 3 --hogs 2

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

typecheck: $(STAMP)
	$(BIN)/mypy

unit: $(STAMP)
	$(BIN)/python -m pytest --cov --cov-report=term:skip-covered; rc=$$?; \
	  if [ $$rc -eq 5 ]; then echo "pytest collected no tests"; exit 0; fi; exit $$rc

bench: $(STAMP)
	$(BIN)/beaconloc bench pf

## make lock: write both lock files from pyproject.toml, keeping every pin that still fits
## (run it after adding or changing a dependency); make lock UPGRADE=1 takes the newest releases
lock: $(STAMP)
	$(BIN)/uv pip compile pyproject.toml requirements/build.in --extra dev $(LOCK_FLAGS) \
	  $(if $(UPGRADE),--upgrade) -o $(LOCK)
	$(BIN)/uv pip compile pyproject.toml requirements/build.in $(LOCK_FLAGS) -c $(LOCK) \
	  -o $(RUNTIME_LOCK)

## make test-latest: lint, types and the suite against today's newest releases, unlocked, in
## a venv of its own (.venv-latest); it says whether `make lock` would stay green
test-latest:
	rm -rf $(LATEST)
	$(PY) -m venv $(LATEST)
	$(LATEST)/bin/python -m pip install --quiet --upgrade pip
	$(LATEST)/bin/python -m pip install --quiet --upgrade --upgrade-strategy eager -e '.[dev]'
	$(LATEST)/bin/python -m pip freeze --exclude-editable > $(LATEST)/versions.txt
	$(LATEST)/bin/ruff check .
	$(LATEST)/bin/ruff format --check .
	$(LATEST)/bin/mypy
	BEACONLOC_TEST_UNLOCKED=1 $(LATEST)/bin/python -m pytest -p no:cacheprovider; rc=$$?; \
	  if [ $$rc -eq 5 ]; then echo "pytest collected no tests"; exit 0; fi; exit $$rc

clean:
	rm -rf $(VENV) $(LATEST) results .pytest_cache .mypy_cache .ruff_cache .coverage
