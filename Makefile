# HyNN-Locate: every target creates/uses the local virtual environment .venv
PYTHON ?= python3.11
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: help venv demo test test-fast docs compose-test lint typecheck format openapi clean

help:  ## list the targets
	@grep -E '^[a-z-]+:.*##' $(MAKEFILE_LIST) | sed 's/:.*## /\t/'

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

venv: $(STAMP)  ## create .venv with every dependency (train, serve, sim, dev)

demo: $(STAMP)  ## the whole system: data, training, service, experiments, load test, report
	$(BIN)/hynn demo

lint: $(STAMP)  ## ruff lint + format check
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

typecheck: $(STAMP)  ## mypy over the packages
	$(BIN)/mypy csi wire model_export service simulator_client loadtest hynn

docs: $(STAMP)  ## build the documentation site strictly (warnings and broken links fail) into build/site
	$(BIN)/mkdocs build --strict --site-dir build/site

test: lint typecheck docs  ## install, lint, type-check, build the docs and run the whole test suite
	$(BIN)/python -m pytest

test-fast: $(STAMP)  ## the edit loop's tier: the tests that start no process and train nothing
	$(BIN)/python -m pytest -m "not slow and not compose" -q

compose-test: $(STAMP)  ## build the images, run the compose topology's fault drills and the swarm stack's
	bash docker/compose-test.sh

format: $(STAMP)  ## apply ruff's formatting and safe fixes
	$(BIN)/ruff check --fix .
	$(BIN)/ruff format .

openapi: $(STAMP)  ## regenerate openapi.yaml from the service
	$(BIN)/hynn openapi

clean:  ## remove caches (not data/, models/ or results/)
	rm -rf .pytest_cache .mypy_cache .ruff_cache build *.egg-info
