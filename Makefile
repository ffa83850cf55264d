# The two commands of the README. Both set up first (idempotent, fast when done already).
PY := .venv/bin/python
export MUJOCO_GL ?= egl
DEMO_DIR := runs/demo

.PHONY: setup demo test test-all bench

setup:
	@bash scripts/setup.sh

demo: setup
	$(PY) -m phoenix.cli demos collect --task Lift --n 4 --workers 2 --out $(DEMO_DIR)/Lift.hdf5 --overwrite
	$(PY) -m phoenix.cli demos inspect $(DEMO_DIR)/Lift.hdf5 --contact-sheet $(DEMO_DIR)/Lift_demo0.png

test: setup
	$(PY) -m pytest -q

test-all: setup
	$(PY) -m pytest -q -m ""

bench: setup
	$(PY) benchmarks/annotator_speed.py
	$(PY) benchmarks/simulator_speed.py
	$(PY) benchmarks/expert_success.py --tasks all --seeds 50
	$(PY) benchmarks/demo_collection.py
