# Two commands do all the set-up on a fresh machine: `make run` and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test lint bench readme clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e ".[envs,test,sb3,ray]"
	touch $(STAMP)

run: $(STAMP)
	$(BIN)/vcrl run labyrinth

test: $(STAMP)
	$(BIN)/python -m pytest -q

# Quality gates (run by .ci/run before the tests): lint, format, types.
lint: $(STAMP)
	$(BIN)/ruff check vcrl tests benchmarks scripts
	$(BIN)/ruff format --check vcrl tests benchmarks scripts
	$(BIN)/mypy

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_decomposition.py

# The README's numbers, figures and command reference, regenerated from benchmarks/results/ and the CLI
# (tests/test_readme.py fails when they drift).
readme: $(STAMP)
	$(BIN)/python scripts/readme.py

clean:
	rm -rf $(VENV) build *.egg-info
