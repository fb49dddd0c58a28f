# Two entry points for a fresh machine; both create their own virtual environment.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
SCENARIO ?= cross
SECONDS ?= 10

.PHONY: setup run test bench clean

$(BIN)/flexfence: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(BIN)/flexfence

setup: $(BIN)/flexfence

## Run the main job on the simulated cell.
run: setup
	$(BIN)/flexfence sim --scenario $(SCENARIO) --seconds $(SECONDS) --out run.npz --preview run.png

## Lint, type-check and run every test.
test: setup
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/ruff format --check src tests benchmarks
	$(BIN)/mypy
	$(BIN)/pytest -q

bench: setup
	$(BIN)/python benchmarks/run_all.py

clean:
	rm -rf $(VENV) run.npz run.png
