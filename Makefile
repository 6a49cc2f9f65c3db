# camsel — `make demo` runs the distributed system, `make test` the test suite (both set up first).
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin

.PHONY: setup demo lockstep realtime simulate test lint bench experiment clean

setup: $(VENV)/.installed

# uv (from PyPI, into the venv) installs the same releases pip resolves, with the downloads in
# parallel: 8 s against pip's 32 s here, caches empty. Like pip --no-compile it leaves bytecode
# to first import (pip compiling every module of every dependency was half of its time).
$(VENV)/.installed: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q uv
	$(BIN)/uv pip install -q --python $(BIN)/python -e '.[test]'
	touch $@

# The main job: a real-time take, 20 camera processes (one per camera), a coordinator and a sim on
# an embedded Zenoh router, at the rate this machine keeps: --rate auto first finds it (the search
# of `camsel capacity`, at most 90 s and 120 Hz; probes in results/demo/capacity/), says which rate
# it chose and why, then plays. Frames overlap; a frame that cannot make its budget is skipped.
demo: setup
	$(BIN)/camsel launch --cameras 20 --markers 300 --cost quantity --first-level greedy --rays 2 \
		--rate auto --pace realtime --frames 600 --out results/demo

# The same world frame after frame: each frame goes out when the previous tree is in; the trees
# equal `camsel simulate`'s and the sustained rate is reported.
lockstep: setup
	$(BIN)/camsel launch --cameras 20 --markers 300 --cost quantity --first-level greedy --rays 2 \
		--pace lockstep --frames 600 --out results/lockstep

# 120 Hz in real time, 10 camera nodes per process (2 camnode processes).
realtime: setup
	$(BIN)/camsel launch --cameras 20 --markers 300 --cost quantity --first-level greedy --rays 2 \
		--rate 120 --pace realtime --per-process 10 --frames 1200 --out results/realtime

# One offline run, no bus.
simulate: setup
	$(BIN)/camsel simulate --cameras 20 --markers 300 --cost quantity --first-level greedy --rays 2

# The whole suite in two steps. Most tests wait on processes they start, so they run on
# TEST_WORKERS pytest-xdist workers (a module's shared take or experiment stays on one worker:
# tests/conftest.py). The tests marked realtime assert what the machine keeps up with (frames
# within a budget, a rate kept, latency bounds): they run after that, one at a time, with nothing
# beside them. Both steps always run and print their slowest 25 tests; `make test` fails if
# either failed. The tests start hundreds of Python processes: src and bench are compiled first,
# and bytecode is written during the run, so that no process compiles them again (an environment
# with PYTHONDONTWRITEBYTECODE set would otherwise have each one compile all it imports).
# 4 workers on 2 cores: the parallel step mostly waits (takes paced in real time, start-ups,
# the browser); a CI run on this 2-core machine took 224 s with 4 against 252 s with 3.
# The browser tests' chromium is installed first, in the background (tests/browsers.py: apt, as
# root, once), so that its download overlaps the set-up and the first tests; the tests that need
# it wait for it, and make waits for it before it ends.
TEST_WORKERS ?= 4
test:
	$(PY) tests/browsers.py & browsers=$$!; \
	status=0; $(MAKE) --no-print-directory setup || status=1; \
	if [ $$status = 0 ]; then $(BIN)/ruff check src tests bench || status=1; fi; \
	if [ $$status = 0 ]; then \
	$(BIN)/python -m compileall -q src bench tests; \
	export PYTHONDONTWRITEBYTECODE=; \
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadgroup --no-loadscope-reorder \
		-m "not realtime" --durations=25 || status=1; \
	$(BIN)/python -m pytest -q -m realtime --durations=25 || status=1; \
	fi; \
	wait $$browsers; exit $$status

lint: setup
	$(BIN)/ruff check src tests bench

bench: setup
	$(BIN)/python bench/core.py

experiment: setup
	$(BIN)/camsel experiment --grid paper --repeats 5 --out results/experiment

clean:
	rm -rf $(VENV) results build src/*.egg-info
