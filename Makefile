# The two commands of the README. Both create .venv on first use.
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
PACKAGES := ohio_opt solvers models problems

.PHONY: demo test lint typecheck unit quick clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	# torch first and exactly pinned: any other request pulls a multi-GB CUDA build.
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e ".[dev,robosuite,ray]"
	# robosuite without its requirements: its mink==0.0.5 (whole-body IK only) needs
	# numpy < 2; the runtime requirements it does use are the `robosuite` extra above.
	$(PY) -m pip install --quiet --no-deps robosuite==1.5.2
	touch $(STAMP)

demo: $(STAMP)
	$(PY) examples/linear_lqr.py

lint: $(STAMP)
	$(VENV)/bin/ruff check $(PACKAGES) examples benchmarks tests

typecheck: $(STAMP)
	$(VENV)/bin/mypy $(PACKAGES)

# CI's quick run (OHIO_QUICK=1, .ci/run) deselects the tests marked slow (pytest's summary
# line counts them as deselected); without OHIO_QUICK they run.
ifeq ($(OHIO_QUICK),1)
PYTEST_SELECT := -m "not slow"
endif

unit: $(STAMP)
	$(PY) -m pytest -rs $(PYTEST_SELECT)

test: lint typecheck unit

clean:
	rm -rf $(VENV) build *.egg-info .mypy_cache .pytest_cache .ruff_cache .hypothesis
