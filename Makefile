# The two commands of the README. Both set up first (idempotent, fast when done already).
PY := .venv/bin/python
export MUJOCO_GL ?= egl

.PHONY: setup demo test test-all bench

setup:
	@bash scripts/setup.sh

demo: setup
	@bash scripts/demo.sh

# Whole test files to each worker (--dist loadfile): their module fixtures are built once.
XDIST := -n auto --maxprocesses 4 --dist loadfile

test: setup
	$(PY) -m pytest -q $(XDIST)

test-all: setup
	$(PY) -m pytest -q $(XDIST) -m ""

bench: setup
	$(PY) benchmarks/annotator_speed.py
	$(PY) benchmarks/simulator_speed.py
	$(PY) benchmarks/expert_success.py --tasks all --seeds 50
	$(PY) benchmarks/demo_collection.py
