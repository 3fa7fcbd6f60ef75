# The few commands a newcomer needs. Everything installs into .venv, pinned.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install test lint typecheck unit serve bench clean

$(STAMP): policy/pyproject.toml training/pyproject.toml client/pyproject.toml requirements-dev.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet torch==2.13.0
	$(BIN)/pip install --quiet -e ./policy -e ./training -e ./client -r requirements-dev.txt
	touch $(STAMP)

install: $(STAMP)  ## create .venv and install every package, pinned

lint: $(STAMP)  ## ruff over the whole tree
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

typecheck: $(STAMP)  ## mypy over the math package
	$(BIN)/mypy policy/d3p_policy

unit: $(STAMP)  ## the test suite
	MUJOCO_GL=egl $(BIN)/python -m pytest -q

test: lint typecheck unit  ## install, lint, type-check and test

serve: $(STAMP)  ## the policy server arrives with the serving milestone (issue 3)
	@echo "make serve: the policy server is not built yet (serving milestone, issue 3)." >&2; exit 2

bench: $(STAMP)  ## forward time of the base network and adaptor on this machine
	$(BIN)/python benchmarks/forward.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .mypy_cache
