# camsel — `make demo` runs the distributed system, `make test` the test suite (both set up first).
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin

.PHONY: setup demo simulate test lint bench experiment clean

setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q -e '.[test]'
	touch $@

# The main job: 20 camera processes, a coordinator and a sim on an embedded Zenoh router.
demo: setup
	$(BIN)/camsel launch --cameras 20 --markers 300 --cost quantity --first-level greedy --rays 2 \
		--rate 120 --frames 600 --out results/demo

# One offline run, no bus.
simulate: setup
	$(BIN)/camsel simulate --cameras 20 --markers 300 --cost quantity --first-level greedy --rays 2

test: setup
	$(BIN)/ruff check src tests bench
	$(BIN)/python -m pytest -q

lint: setup
	$(BIN)/ruff check src tests bench

bench: setup
	$(BIN)/python bench/core.py

experiment: setup
	$(BIN)/camsel experiment --grid paper --repeats 5 --out results/experiment

clean:
	rm -rf $(VENV) results build src/*.egg-info
