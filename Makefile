# Two commands matter: `make demo` (the main job) and `make test` (the tests).
# Both create the virtual environment .venv on first use.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.safemeta-installed

.PHONY: demo demo-quick test test-slow lint format bench docs clean mutation

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	# The CPU build of torch, pinned, so that no multi-GB CUDA build is ever pulled.
	$(BIN)/python -m pip install --quiet torch==2.13.0
	$(BIN)/python -m pip install --quiet -e '.[all,dev,docs]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/safemeta demo

demo-quick: $(STAMP)
	$(BIN)/safemeta demo --quick

lint: $(STAMP)
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/ruff format --check src tests benchmarks
	$(BIN)/lint-imports

format: $(STAMP)
	$(BIN)/ruff check --fix src tests benchmarks
	$(BIN)/ruff format src tests benchmarks

test: lint
	$(BIN)/python -m pytest -q -n 2 --dist loadfile -m "not slow"

test-slow: $(STAMP)
	$(BIN)/python -m pytest -q -n 2 -m slow

docs: $(STAMP)
	$(BIN)/python scripts/gen_docs.py --check
	$(BIN)/mkdocs build --strict

# Mutation testing of adaptation/, meta/ and rollouts/estimate.py (mutmut), file by file:
# `make mutation FILES="src/safemeta/meta/calibration.py ..."` (default: every file; slow).
mutation: $(STAMP)
	$(BIN)/python scripts/mutation.py $(FILES)

bench: $(STAMP)
	$(BIN)/safemeta bench --json benchmarks/results/bench.json

clean:
	rm -rf $(VENV) build dist site .pytest_cache .ruff_cache
