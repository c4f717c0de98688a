# moorwatch: `make demo` runs the main job, `make test` the tests. Both set up .venv first.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-stamp
# small dense matrices: one BLAS thread is faster and keeps timings steady on 2 cores
export OPENBLAS_NUM_THREADS ?= 1

.PHONY: demo test check lint bench calibrate clean

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --disable-pip-version-check -e '.[test]'
	@touch $(STAMP)

demo: $(STAMP)
	$(BIN)/moorwatch demo

test: $(STAMP) lint
	$(BIN)/python -m pytest -q

# the fast inner loop: lint and the unit tests (no network, files, real time or Monte Carlo)
check: $(STAMP) lint
	$(BIN)/python -m pytest -q -m unit

lint: $(STAMP)
	$(BIN)/ruff check .

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_model.py

calibrate: $(STAMP)
	$(BIN)/python scripts/calibrate_aerostat_50m.py

clean:
	rm -rf $(VENV) demo-output .pytest_cache .ruff_cache
