# The two set-up commands of the README. Both create .venv on first use.
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo reproduce test test-loaded lint typecheck unit bench clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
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

clean:
	rm -rf $(VENV) results .pytest_cache .mypy_cache .ruff_cache .coverage
