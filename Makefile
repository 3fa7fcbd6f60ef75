# The few commands a newcomer needs. Everything installs into .venv, pinned.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install test lint typecheck unit serve bench proto clean

PACKAGES := proto policy sim client server training loadtest

$(STAMP): $(foreach p,$(PACKAGES),$(p)/pyproject.toml) requirements-dev.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet torch==2.13.0
	$(BIN)/pip install --quiet $(foreach p,$(PACKAGES),-e ./$(p)) -r requirements-dev.txt
	touch $(STAMP)

install: $(STAMP)  ## create .venv and install every package, pinned

lint: $(STAMP)  ## ruff over the whole tree
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

typecheck: $(STAMP)  ## mypy over the math, server and client packages
	$(BIN)/mypy policy/d3p_policy sim/d3p_sim server/d3p_server client/d3p_client

unit: $(STAMP)  ## the test suite
	MUJOCO_GL=egl $(BIN)/python -m pytest -q

test: lint typecheck unit  ## install, lint, type-check and test

serve: $(STAMP)  ## the policy server with the bundled policy: gRPC :50051, HTTP :8000
	$(BIN)/d3p-server

proto: $(STAMP)  ## regenerate the committed gRPC stubs from proto/d3p/v1/policy.proto and proto/d3p/kserve/v2/inference.proto
	PYTHON=$(BIN)/python proto/generate.sh

bench: $(STAMP)  ## forward time of the base network and adaptor on this machine
	$(BIN)/python benchmarks/forward.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .mypy_cache
