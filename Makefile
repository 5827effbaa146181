PY ?= .venv/bin/python

.PHONY: setup lint test bench

setup:
	bash scripts/setup.sh

lint:
	$(PY) -m ruff check src tests benchmarks
	$(PY) -m ruff format --check src tests benchmarks
	$(PY) -m mypy
	$(dir $(PY))lint-imports
	$(PY) scripts/cli_reference.py --check
	$(PY) scripts/check_links.py

test:
	OMP_NUM_THREADS=1 OMP_WAIT_POLICY=PASSIVE $(PY) -m pytest -m "not slow" -q

bench:
	$(PY) -m benchmarks.sim_speed
