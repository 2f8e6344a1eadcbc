# Two entry points, each creating its own virtual environment on first use:
#   make demo   run Novelty Search on HardMaze (2 seeds, 20,000 evaluations each) on the CPU
#   make demo-stax   a short STAX run on Curling (10,000 evaluations; about 6 minutes on 2 cores)
#   make test   the test suite without the tests marked slow (about 11 minutes on 2 cores from a fresh clone, install included)
#   make test-slow   the slow tests: multi-seed searches, the table envs through the CLI, learned fingerprints
#   make all-tests   make test and make test-slow
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: demo demo-stax test test-slow all-tests lint docs bench clean

$(BIN)/activate:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip

# iisignature (the signatures' independent reference in the tests) builds from source against the
# installed numpy; where it cannot build, those comparisons skip.
$(VENV)/.installed: pyproject.toml | $(BIN)/activate
	$(BIN)/python -m pip install -q -e '.[test]'
	$(BIN)/python -m pip install -q wheel && $(BIN)/python -m pip install -q --no-build-isolation iisignature==0.24 \
		|| echo "iisignature did not build: tests/test_signatures.py will skip its comparisons"
	touch $@

demo: $(VENV)/.installed
	$(BIN)/qdjax run ns hardmaze --budget 20000 --seeds 2 --out runs/demo --overwrite

demo-stax: $(VENV)/.installed
	$(BIN)/qdjax run stax curling --budget 10000 --set descriptor.epochs=5 --set env.episode_length=200 \
		--out runs/demo-stax --overwrite --compile-cache runs/.xla-cache

# The learned-space tests run in their own process: their autoencoder programs would otherwise
# add to the memory that the rest of the suite's compiled programs keep (CI has 24 GiB).
# The README's test command, and what CI runs (.ci/run): lint, the API docs, the tests not marked slow.
# The tests run in TEST_WORKERS processes (pytest-xdist; a file per process at a time, so that a
# file's shared compiled programs are built once): the suite spends most of its time compiling,
# one core per program, so on 2 cores 2 workers take 0.69x the time of one (522 s against 760 s,
# measured 2026-12-20). The learned-space file is split test by test. TEST_WORKERS=0: one process.
TEST_WORKERS ?= 2
PYTEST := $(BIN)/python -m pytest -q -n $(TEST_WORKERS)
test: lint docs
	$(PYTEST) --dist loadfile -m "not slow" --durations=15 --ignore=tests/test_learned.py
	$(PYTEST) --dist load -m "not slow" --durations=10 tests/test_learned.py

# The slow tests compile with XLA's default optimisation (QDJAX_TEST_OPT=1, tests/xla_flags.py):
# they are not compile-bound, and SERENE-on-Curling's comparisons at 12,000 evaluations and 4 seeds
# did not hold without it (Curling's chaotic paths move with the compiler's reordered sums).
test-slow: $(VENV)/.installed
	QDJAX_TEST_OPT=1 $(PYTEST) --dist loadfile -m slow --durations=15 --ignore=tests/test_learned.py
	QDJAX_TEST_OPT=1 $(PYTEST) --dist load -m slow --durations=10 tests/test_learned.py

lint: $(VENV)/.installed
	$(BIN)/ruff check qdjax envs tests benchmarks examples docs

# The API reference, from the docstrings (pdoc): docs/api/index.html. Fails on a broken import.
docs: $(VENV)/.installed
	$(BIN)/pdoc -o docs/api qdjax envs 2>&1 | tee $(VENV)/pdoc.log
	@! grep -qi "warn\|error" $(VENV)/pdoc.log || (echo "pdoc warned: see above"; exit 1)

all-tests: test test-slow

bench: $(VENV)/.installed
	$(BIN)/python benchmarks/throughput.py

clean:
	rm -rf $(VENV) runs .pytest_cache docs/api
