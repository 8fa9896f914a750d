# mkgrid: `make run` sets up and generates the default grid; `make test` sets up and runs the tests.
PYTHON ?= python3
VENV   ?= .venv
BIN     = $(VENV)/bin
OUT    ?= mkgrid-out

.PHONY: run test lint setup benchmark clean wheel wheel-check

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
	$(BIN)/ruff check src tests benchmarks docs/scripts examples

test: setup lint
	$(BIN)/python -m pytest -q

# the packaging check of CI: build the wheel, install it into a fresh venv and run the CLI from it (outside the
# source tree), so that a package file or entry point missing from the wheel fails
WHEEL_VENV ?= .venv-wheel
wheel: setup
	rm -rf dist
	$(BIN)/python -m build --wheel --outdir dist . > /dev/null

wheel-check: wheel
	rm -rf $(WHEEL_VENV)
	$(PYTHON) -m venv $(WHEEL_VENV)
	$(WHEEL_VENV)/bin/pip install --quiet -r requirements-pinned.txt
	$(WHEEL_VENV)/bin/pip install --quiet --no-deps dist/mkgrid-*.whl
	cd $$(mktemp -d) && $(abspath $(WHEEL_VENV))/bin/python -c "import mkgrid, sys; \
	  sys.exit(0 if '$(abspath $(WHEEL_VENV))' in mkgrid.__file__ else 'mkgrid imported from ' + mkgrid.__file__)" \
	  && $(abspath $(WHEEL_VENV))/bin/mkgrid --version \
	  && $(abspath $(WHEEL_VENV))/bin/mkgrid solve --example 1 --n 16 --out out --mesh out/grid.vtu --quiet \
	  && test -s out/report.json && test -s out/grid.vtu && test -s out/grid.png
	@echo "wheel-check: the installed wheel ran"

benchmark: setup
	$(BIN)/python benchmarks/run.py --full --write BENCHMARKS.md

clean:
	rm -rf $(VENV) $(WHEEL_VENV) $(OUT) build dist src/*.egg-info
