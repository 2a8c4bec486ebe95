# Two entry points: `make demo` (the main job) and `make test` (the suite).
# Both create .venv and install what they need on a fresh clone: the package with every extra
# (demo: the web demo, prepare: dataset preparation, test: the suite) at the exact versions of
# constraints.txt.
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
DEMO_OUT ?= demo_output
DEMO_PROMPT ?= a person walks forward and turns left.
DEMO_SECONDS ?= 6

.PHONY: demo test test-slow lint venv clean bench

$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -c constraints.txt -e '.[demo,prepare,test]'
	touch $(STAMP)

venv: $(STAMP)

# text -> motion with the model bundled in src/dcmotion/assets/model (offline)
demo: $(STAMP)
	$(BIN)/dcmotion generate "$(DEMO_PROMPT)" --seconds $(DEMO_SECONDS) -o $(DEMO_OUT) --force

# the suite in TEST_WORKERS processes (pytest-xdist; a test file stays in one process), without
# the tests marked slow; test-slow runs those (the whole real dataset, Blender, multi-process
# table runs); CI (.ci/run) runs both
TEST_WORKERS ?= auto
test: $(STAMP) lint
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadfile -m "not slow"

test-slow: $(STAMP)
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadfile -m slow

# ruff: the code is formatted ([tool.ruff] in pyproject.toml) and lint-free
lint: $(STAMP)
	$(BIN)/ruff format --check .
	$(BIN)/ruff check .

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_motion.py

clean:
	rm -rf $(VENV) $(DEMO_OUT) .pytest_cache
