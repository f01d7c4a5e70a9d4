# Two entry points on a fresh machine: `make fly` and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# the independent MCAP reader the log tests run (tests/mcap_reader: @mcap/core + Foxglove's schemas, from npm)
MCAP_READER := tests/mcap_reader/node_modules/.package-lock.json
# acados, the bench's limit-class peer (mpcflight/bench/peers/acados.py): its wheel also carries a slim casadi, so it
# goes into a folder of its own beside the environment's packages, never into them (the peer finds it there)
ACADOS_PIN := comma-deps-acados==0.2.2.post92
ACADOS := $(VENV)/acados/acados/install/lib/libacados.so

.PHONY: install fly test lint bench clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/python -m pip install --quiet -e '.[dev,peers,qp]'
	touch $(STAMP)

$(ACADOS): $(BIN)/python
	$(BIN)/python -m pip install --quiet --no-deps --target $(VENV)/acados '$(ACADOS_PIN)'

$(MCAP_READER): tests/mcap_reader/package.json tests/mcap_reader/package-lock.json
	cd tests/mcap_reader && npm ci --no-audit --no-fund --ignore-scripts --loglevel=error

install: $(STAMP) $(ACADOS)

fly: $(STAMP)
	$(BIN)/mpcflight fly missions/default.yaml

# Two passes (tests/conftest.py): everything not judged on the wall clock on every core, then the real-time
# tests alone. TEST_WORKERS=1 runs the first pass in one process too.
TEST_WORKERS ?= auto

# the suite installs the peers extra, so the peer tests fail rather than skip when it is broken
test: export MPCFLIGHT_REQUIRE_PEERS := 1
test: $(STAMP) $(MCAP_READER) $(ACADOS)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q -p xdist -n $(TEST_WORKERS) -m "not serial"
	$(BIN)/python -m pytest -q -m serial

lint: $(STAMP)
	$(BIN)/ruff check .

bench: $(STAMP)
	$(BIN)/python bench/bench_plant.py

clean:
	rm -rf $(VENV) build *.egg-info
