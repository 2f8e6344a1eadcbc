# Two entry points, each creating its own virtual environment on first use:
#   make demo   run Novelty Search on HardMaze (2 seeds, 20,000 evaluations each) on the CPU
#   make demo-stax   a short STAX run on Curling (10,000 evaluations; about 6 minutes on 2 cores)
#   make test   the test suite without the tests marked slow (about 12 minutes on 2 cores)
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
test: lint docs
	$(BIN)/python -m pytest -q -m "not slow" --durations=15 --ignore=tests/test_learned.py
	$(BIN)/python -m pytest -q -m "not slow" --durations=10 tests/test_learned.py

test-slow: $(VENV)/.installed
	$(BIN)/python -m pytest -q -m slow --durations=15 --ignore=tests/test_learned.py
	$(BIN)/python -m pytest -q -m slow --durations=10 tests/test_learned.py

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
