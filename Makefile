# The two README commands: `make run` (the main job) and `make test`. Both set up what is missing.
# `make test-fast` is the inner loop (the cores' unit tests: no DDS, no FE, nothing slow), `make lint`
# runs ruff on the tree and mypy on the cores (pyproject.toml lists them).
SHELL := /bin/bash
VENV := $(CURDIR)/.venv
ROS_ENV := VIRTUAL_ENV=$(VENV) PATH=$(VENV)/bin:$$PATH AMENT_PREFIX_PATH=$(VENV) \
	ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST FASTDDS_BUILTIN_TRANSPORTS=UDPv4
PYTEST_ARGS ?=
# make test runs Hypothesis derandomized (the ci profile, test/conftest.py) unless the caller names one
HYPOTHESIS_PROFILE ?= ci

.PHONY: setup run test test-fast lint bench
setup:
	@bash scripts/setup_env.sh

run: setup
	@$(ROS_ENV) morl-run --schedule config/run.yaml --out out/runs/$$(date +%Y%m%d-%H%M%S)

test: setup
	@$(ROS_ENV) HYPOTHESIS_PROFILE=$(HYPOTHESIS_PROFILE) python -m pytest -q $(PYTEST_ARGS)

test-fast: setup
	@$(ROS_ENV) python -m pytest -q -m "not ros and not fem and not slow" $(PYTEST_ARGS)

lint: setup
	@$(ROS_ENV) ruff check . && $(ROS_ENV) mypy

bench: setup
	@$(ROS_ENV) bash -c 'for b in bench/bench_*.py; do echo "== $$b"; python $$b || exit 1; done'
