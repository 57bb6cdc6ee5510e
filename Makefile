# Fresh-machine entry points. `make demo` and `make test` each create .venv, install the CPU build of
# torch 2.13.0 and this package (building the C++ ops), then run.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.flowdepth-installed
EXTRAS ?= test,triton,tensorboard,viz
# the test suite's worker processes: one per core of a 2-core CI machine
TEST_WORKERS ?= 2
# seconds: a hang guard per test, and when `make test` stops starting tests (see the test target)
TEST_TIMEOUT ?= 1200
TEST_SESSION_TIMEOUT ?= 2700

.PHONY: install demo test test-fast bench asan-test package-check lint clean

$(STAMP): pyproject.toml setup.py $(wildcard csrc/*.cpp csrc/*/*.cpp csrc/*/*.h csrc/*/*.inc)
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip setuptools wheel
	# torch first and pinned (the package itself accepts torch >= 2.6): a plain `torch`
	# requirement would pull a multi-GB CUDA build.
	$(BIN)/python -m pip install --quiet torch==2.13.0
	# No build isolation: an isolated build env would fetch its own torch to compile against.
	$(BIN)/python -m pip install --quiet --no-build-isolation -e ".[$(EXTRAS)]"
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/flowdepth demo

test: $(STAMP)
	# FLOWDEPTH_REQUIRE_CPP=1: a C++ extension that did not build fails the run instead of
	# skipping every C++ test. TEST_WORKERS processes (pytest-xdist) share the test files, a file
	# stays in one worker (its module fixtures are built once); each starts with one torch thread
	# (OMP_NUM_THREADS; tests that need more threads set them), and idle OpenMP threads sleep
	# (OMP_WAIT_POLICY) instead of spinning against the other worker's cores. A test still running
	# after TEST_TIMEOUT seconds fails with its traceback (the longest takes about 7 minutes); no
	# test starts after TEST_SESSION_TIMEOUT seconds, so that the failures and the slowest tests
	# are printed before the CI limit of 90 minutes ends the run (the suite takes about 13).
	FLOWDEPTH_REQUIRE_CPP=1 OMP_NUM_THREADS=1 OMP_WAIT_POLICY=PASSIVE $(BIN)/python -m pytest \
		tests benchmarks -q --benchmark-disable -n $(TEST_WORKERS) --dist loadfile --durations=15 \
		--timeout=$(TEST_TIMEOUT) --session-timeout=$(TEST_SESSION_TIMEOUT)

test-fast: $(STAMP)
	$(BIN)/python -m pytest tests -q -m "not slow"

bench: $(STAMP)
	$(BIN)/python -m pytest benchmarks --benchmark-only

# sdist -> wheel -> fresh venv (beside this torch, --no-deps) -> the ops on the C++ backend.
package-check: $(STAMP)
	PYTHON=$(BIN)/python bash scripts/check_wheel.sh

# The op tests against an -fsanitize=address,undefined build of the extension (slow).
asan-test: $(STAMP)
	PYTHON=$(BIN)/python bash scripts/asan_test.sh

# ruff, and clang-format (.clang-format) over the C++ sources; both from the [dev] extra.
lint:
	ruff format --check . && ruff check .
	clang-format --dry-run -Werror csrc/*.cpp csrc/*/*.cpp csrc/*/*.h csrc/*/*.inc

clean:
	rm -rf build *.egg-info flowdepth_ops/_C*.so
