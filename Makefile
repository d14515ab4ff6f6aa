# Two entry points that set everything up on a fresh machine:
#   make demo   the whole chain on this machine: broker, mock vehicles, daemon, tasks over MQTT (docs/demo.md)
#   make test   lint, type-check, run the test suite, and check the wheel as a user installs it
# Each creates .venv with the project and its test tools on first use.

PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test lint typecheck mosquitto wheel-check bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/uavsched demo --seed 0 --out demo-out

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

typecheck: $(STAMP)
	$(BIN)/mypy

# The daemon's tests need a real MQTT broker: install mosquitto when it is missing (Debian, as root).
mosquitto:
	@command -v mosquitto >/dev/null 2>&1 || test -x /usr/sbin/mosquitto || \
	  { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq mosquitto >/dev/null; }

# The wheel built from the checkout, installed (not editable) into a fresh venv outside it, then
# run from outside it: the core install's commands and the default policy, a missing extra
# named, a short demo with the demo extra (.ci/wheel-check; 1-2 minutes with pip's cache).
wheel-check: $(STAMP)
	PYTHON=$(PYTHON) .ci/wheel-check $(BIN)/python

test: lint typecheck mosquitto wheel-check
	$(BIN)/pytest -q

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_simulator.py

clean:
	rm -rf $(VENV) .mypy_cache .ruff_cache .pytest_cache build /tmp/uavsched-wheel-check
