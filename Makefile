# camsel — `make demo` runs the distributed system, `make test` the test suite (both set up first).
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin

.PHONY: setup demo realtime simulate test lint bench experiment clean

setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q -e '.[test]'
	touch $@

# The main job: 20 camera processes, a coordinator and a sim on an embedded Zenoh router.
# Lock-step pacing: 20 Python processes on 2 cores cannot keep 120 Hz (bench/README.md), so each
# frame goes out when the previous tree is in; the trees equal `camsel simulate`'s, and the sustained
# rate and the frames late against 120 Hz are reported.
demo: setup
	$(BIN)/camsel launch --cameras 20 --markers 300 --cost quantity --first-level greedy --rays 2 \
		--rate 120 --pace lockstep --frames 600 --out results/demo

# The same world played in real time at 120 Hz, 10 camera nodes per process (2 camnode processes).
realtime: setup
	$(BIN)/camsel launch --cameras 20 --markers 300 --cost quantity --first-level greedy --rays 2 \
		--rate 120 --pace realtime --per-process 10 --frames 600 --out results/realtime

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
