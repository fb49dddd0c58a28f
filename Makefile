# Two entry points for a fresh machine; both create their own virtual environment.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
SCENARIO ?= shift
SECONDS ?=
MODE ?=

.PHONY: setup browser run test fuzz mutate bench clean

$(BIN)/flexfence: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(BIN)/flexfence

setup: $(BIN)/flexfence

# The tests' extras: the realsense SDK (its test pushes frames through the real library)
# and the distribution's libusb its wheel loads, installed as root where it is missing.
$(VENV)/.test-extras: $(BIN)/flexfence
	@if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then \
		if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
			apt-get update -qq && apt-get install -y -qq libusb-1.0-0; \
		else echo "libusb-1.0-0 is missing: the RealSense tests skip (apt-get install libusb-1.0-0 as root)"; fi; \
	fi
	$(BIN)/python -m pip install --quiet -e '.[dev,realsense]'
	touch $@

## The dashboard's browser test drives the distribution's Chromium: installed when missing.
browser:
	@[ -x /usr/bin/chromium ] || (apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium)

## Run the fence live on the simulated cell until Ctrl-C (SECONDS=30: a bounded run).
run: setup
	$(BIN)/flexfence run --scenario $(SCENARIO) $(if $(MODE),--mode $(MODE)) $(if $(SECONDS),--seconds $(SECONDS))

## Lint, type-check and run every test.
test: setup $(VENV)/.test-extras browser
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/ruff format --check src tests benchmarks
	$(BIN)/mypy
	$(BIN)/pytest -q

## Property tests with random draws and 20x the examples (the default "ci" profile is
## derandomized, without an example database; see tests/conftest.py).
fuzz: setup
	HYPOTHESIS_PROFILE=fuzz $(BIN)/pytest -q -p no:cacheprovider $$(grep -rl --include='test_*.py' 'from hypothesis import' tests)

## Mutation testing of the intrusion filters, collision history and proximity paths
## ([tool.mutmut] in pyproject.toml): every surviving mutant is listed at the end.
mutate: setup
	rm -rf mutants
	$(BIN)/mutmut run --max-children 2
	$(BIN)/mutmut results

bench: setup
	$(BIN)/python benchmarks/run_all.py

clean:
	rm -rf $(VENV) run.npz run.png .flexfence mutants
