# The few commands a newcomer needs. Everything installs into .venv, at the versions of
# requirements.lock (a pip constraints file; `make lock` re-resolves it from requirements.in).
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
LOCK := requirements.lock

.PHONY: install test lint typecheck unit serve bench proto lock clean

PACKAGES := proto policy sim client server training loadtest

$(STAMP): $(foreach p,$(PACKAGES),$(p)/pyproject.toml) requirements-dev.txt $(LOCK)
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -c $(LOCK) torch==2.13.0
	$(BIN)/pip install --quiet -c $(LOCK) $(foreach p,$(PACKAGES),-e ./$(p)) -r requirements-dev.txt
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

# The lock leaves out this repository's packages and torch (pinned above; its CPU or CUDA build is
# the machine's choice), and is resolved for Linux x86_64 and Python 3.11 from the public index.
lock: $(STAMP)  ## re-resolve requirements.lock from requirements.in after changing a dependency
	$(BIN)/uv pip compile requirements.in -o $(LOCK) --quiet --python-version 3.11 --python-platform x86_64-manylinux_2_28 \
	  $(foreach p,$(PACKAGES),--no-emit-package d3p-$(p)) --no-emit-package torch

bench: $(STAMP)  ## forward time of the base network and adaptor on this machine
	$(BIN)/python benchmarks/forward.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .mypy_cache
