# Two entry points that set everything up on a fresh machine:
#   make demo   the whole chain on this machine: broker, mock vehicles, daemon, tasks over MQTT (docs/demo.md)
#   make test   lint, type-check and run the test suite
# Each creates .venv with the project and its test tools on first use.

PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test lint typecheck mosquitto bench clean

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

test: lint typecheck mosquitto
	$(BIN)/pytest -q

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_simulator.py

clean:
	rm -rf $(VENV) .mypy_cache .ruff_cache .pytest_cache
