# bptdata: `make help` lists the targets.
PY ?= python3.11
VENV ?= .venv
BIN := $(VENV)/bin
PYTHON := $(BIN)/python

.DEFAULT_GOAL := help
.PHONY: help install test demo bench lint format clean

help: ## list the targets
	@grep -E '^[a-z-]+:.*## ' $(MAKEFILE_LIST) | awk 'BEGIN {FS = ":.*## "}; {printf "  make %-10s %s\n", $$1, $$2}'

$(BIN)/activate:
	@command -v $(PY) >/dev/null 2>&1 || { echo "need $(PY) (set PY=...)"; exit 1; }
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

install: $(BIN)/activate ## create .venv and install bptdata with the train, ray and dev extras (CPU torch)
	$(BIN)/pip install -q "torch==2.13.0"
	$(BIN)/pip install -q -e ".[train,ray,dev]"

test: install ## run the test suite (corpus tests skip when ../shared is absent)
	$(PYTHON) -m pytest -q

demo: install ## generate a small corpus and run the whole chain on it
	$(BIN)/bptdata demo --out demo-out

bench: install ## print the benchmark figures quoted in the README
	$(PYTHON) bench/bench_codec.py
	$(PYTHON) bench/bench_ingest.py --repeat 10
	$(PYTHON) bench/bench_tokenize.py
	$(PYTHON) bench/bench_stats.py
	$(PYTHON) bench/bench_train.py
	$(PYTHON) bench/bench_engines.py

lint: install ## ruff check and format check
	$(BIN)/ruff check bptdata tests bench
	$(BIN)/ruff format --check bptdata tests bench

format: install ## apply ruff's formatting and fixes
	$(BIN)/ruff format bptdata tests bench
	$(BIN)/ruff check --fix bptdata tests bench

clean: ## remove build outputs and caches (keeps .venv)
	rm -rf build *.egg-info .pytest_cache .ruff_cache .hypothesis demo-out
	find . -name __pycache__ -prune -exec rm -rf {} +
