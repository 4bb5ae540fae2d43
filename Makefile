# wnm3d: the curriculum as restartable file targets. `make help` lists the targets.
SHELL := bash
.SHELLFLAGS := -eu -o pipefail -c
.DELETE_ON_ERROR:
MAKEFLAGS += --no-builtin-rules

PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
RECIPE ?= smoke

.PHONY: help setup test bench

help: ## List the targets with one line each
	@grep -E '^[a-zA-Z0-9_-]+:.*## ' $(MAKEFILE_LIST) | sed -E 's/^([^:]+):.*## (.*)/\1\t\2/' | expand -t 14

$(BIN)/wnm3d: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[test]'
	@touch $@

setup: $(BIN)/wnm3d ## Create .venv/ and install wnm3d with its test extras

test: $(BIN)/wnm3d ## Run the test suite (sets up first if needed)
	$(BIN)/pytest

bench: $(BIN)/wnm3d ## Print the benchmark figures (rendering, planning)
	$(BIN)/wnm3d bench render --resolution 64x128 --batch 64 --json
	$(BIN)/wnm3d bench render --resolution 160x320 --batch 64 --json
	$(BIN)/wnm3d bench expert --json
