# Set-up is automatic: every target creates .venv at the repo root when it is missing.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: venv demo lint test test-fast test-all bench docs clean

venv: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	# torch first, pinned to the CPU build (constraints.txt), so nothing pulls a CUDA build.
	$(BIN)/python -m pip install -q -c constraints.txt torch
	$(BIN)/python -m pip install -q -c constraints.txt -e '.[test,plot,render,train,tune,zoo,ray,docs]'
	# the physics and the MPCs compiled into numba's cache once, here (about 2 minutes), not in the first command
	$(BIN)/python -m agents.warmup >/dev/null
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/python -m agents.demo --out results

# The tools that keep the house (pyproject.toml: [tool.ruff], [tool.mypy]); `make test` runs them first.
lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy

# The suite on every core (pytest-xdist), after the lint. The 25 slowest tests are listed at the end: the
# suite's budget is 15 minutes on a quiet 2-core machine (docs/install.md).
test: lint
	$(BIN)/python -m pytest -q -n auto --durations=25

# The quick loop: everything but the `slow` and `expensive` tests.
test-fast: $(STAMP)
	$(BIN)/python -m pytest -q -n auto -m 'not expensive and not slow'

test-all: $(STAMP)
	$(BIN)/python -m pytest -q -n auto --durations=25 -m ''

# The documentation site (docs/_build/html): Sphinx + MyST, every warning an error (tests/test_docs.py builds it too).
docs: $(STAMP)
	$(BIN)/python -m sphinx -W --keep-going -b html docs docs/_build/html

clean:
	rm -rf $(VENV) build *.egg-info
