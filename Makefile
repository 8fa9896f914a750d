# mkgrid: `make run` sets up and generates the default grid; `make test` sets up and runs the tests.
PYTHON ?= python3
VENV   ?= .venv
BIN     = $(VENV)/bin
OUT    ?= mkgrid-out

.PHONY: run test lint setup benchmark clean wheel wheel-check setup-mpi test-mpi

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

# the distributed backend (docs/scaling.md): MPI from the system, PETSc, mpi4py and petsc4py built from PyPI's sources
# into the same venv (measured cold: 34 min on 2 cores shared with other work, 16.6 min idle; 13 s once pip's cache holds
# the wheels).  Idempotent: nothing is done where both import.  `make test` never needs it.
PETSC_VERSION ?= 3.26.1
PETSC_CONFIGURE_OPTIONS ?= --with-fc=0 --with-cuda=0 --with-x=0 --with-debugging=0
MPI_APT = libopenmpi-dev openmpi-bin liblapack-dev
# OpenMPI refuses to run as root without the first two (or --allow-run-as-root), and its waiting ranks poll unless
# told to yield (measured 2.3x faster on 2 ranks of cores shared with other work); MPICH ignores them
MPI_ENV = OMPI_ALLOW_RUN_AS_ROOT=1 OMPI_ALLOW_RUN_AS_ROOT_CONFIRM=1 OMPI_MCA_mpi_yield_when_idle=1
MPIEXEC ?= mpiexec --oversubscribe

setup-mpi: setup
	@if $(BIN)/python -c "import mpi4py, petsc4py" 2>/dev/null; then \
	  echo "setup-mpi: mpi4py and petsc4py are installed in $(VENV)"; \
	else \
	  if ! command -v mpicc > /dev/null; then \
	    if [ "$$(id -u)" = 0 ]; then apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q $(MPI_APT); \
	    else echo "setup-mpi: install MPI first: sudo apt-get install $(MPI_APT)"; exit 1; fi; \
	  fi && \
	  PETSC_CONFIGURE_OPTIONS="$(PETSC_CONFIGURE_OPTIONS)" $(BIN)/pip install --quiet petsc==$(PETSC_VERSION) && \
	  $(BIN)/pip install --quiet --no-binary mpi4py mpi4py && \
	  PETSC_DIR=$$($(BIN)/python -c "import petsc; print(petsc.get_petsc_dir())") \
	    $(BIN)/pip install --quiet petsc4py==$(PETSC_VERSION) && \
	  $(BIN)/python -c "import mpi4py, petsc4py; petsc4py.init(); from petsc4py import PETSc; \
	    print('setup-mpi: PETSc', '.'.join(map(str, PETSc.Sys.getVersion())), 'mpi4py', mpi4py.__version__)"; \
	fi

# the MPI tests (tests/mpi, skipped by `make test`) on 1 and 2 ranks
# (under a time limit: a rank that fails alone inside PETSc leaves the others waiting in a collective)
MPI_TEST_TIMEOUT ?= 1200
test-mpi: setup-mpi
	$(MPI_ENV) MKGRID_MPI_TESTS=1 timeout $(MPI_TEST_TIMEOUT) $(MPIEXEC) -n 1 $(BIN)/python -m pytest -q -x \
	  -p no:cacheprovider tests/mpi
	$(MPI_ENV) MKGRID_MPI_TESTS=1 timeout $(MPI_TEST_TIMEOUT) $(MPIEXEC) -n 2 $(BIN)/python -m pytest -q -x \
	  -p no:cacheprovider tests/mpi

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
