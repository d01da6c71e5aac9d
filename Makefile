# virtual_cavity: `make demo` runs scenario 5 and prints its metrics; `make test` runs the tests
# (`make test-fast`: the fast tier, docs/testing.md).
# Both create the virtual environment .venv (Python 3.11, the version the ROS 2 Jazzy wheels
# on PyPI are built for) and install the package with its ROS 2 wheels when it is missing.
PYTHON ?= python3.11
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
DEMO_DURATION ?= 1.0
DEMO_ENGINE ?= distributed
# pytest-xdist workers of `make test` (docs/testing.md; TEST_JOBS=0: one process)
TEST_JOBS ?= 2
XDIST  := $(if $(filter 0,$(TEST_JOBS)),,-n $(TEST_JOBS) --dist loadfile)

.PHONY: venv demo test test-fast test-loaded bench clean

$(STAMP): setup.py package.xml
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "make: $(PYTHON) not found (the ROS 2 Jazzy wheels need Python 3.11); set PYTHON=..."; exit 2; }
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[ros,test,docs]'
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(BIN)/vcav run 5 --engine $(DEMO_ENGINE) --duration $(DEMO_DURATION) --out out/demo

test: $(STAMP)
	$(BIN)/python -m pytest -q --durations=25 $(XDIST) test

# the fast tier (under 60 s on 2 cores): no ROS 2 node processes, no slow test (pytest.ini);
# in one process (on 2 workers it took longer: each worker collects the suite)
test-fast: $(STAMP)
	$(BIN)/python -m pytest -q -m 'not ros and not slow' test

# the suite RUNS times in a row beside two busy-loop processes (a loaded 2-core CI machine)
RUNS ?= 3
test-loaded: $(STAMP)
	PYTEST_XDIST='$(XDIST)' bash test/loaded_suite.sh $(RUNS)

bench: $(STAMP)
	$(BIN)/python benchmarks/inprocess_rate.py

clean:
	rm -rf out build install log
