# mkgrid: `make run` sets up and generates the default grid; `make test` sets up and runs the tests.
PYTHON ?= python3
VENV   ?= .venv
BIN     = $(VENV)/bin
OUT    ?= mkgrid-out

.PHONY: run test lint setup benchmark clean

$(BIN)/mkgrid: pyproject.toml requirements-pinned.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -r requirements-pinned.txt
	$(BIN)/pip install --quiet --no-deps -e .
	@touch $@

setup: $(BIN)/mkgrid

run: setup
	$(BIN)/mkgrid solve --example 1 --n 80 --out $(OUT)

lint: setup
	$(BIN)/ruff check src tests benchmarks docs/scripts

test: setup lint
	$(BIN)/python -m pytest -q

benchmark: setup
	$(BIN)/python benchmarks/run.py --full --write BENCHMARKS.md

clean:
	rm -rf $(VENV) $(OUT) build src/*.egg-info
