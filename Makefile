# egoavatar — every install and build step lives here.
SHELL := /bin/bash
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
PIP := $(BIN)/pip --disable-pip-version-check -q
SUBJECT ?= s1
SUBJECTS := s1 s2 s3

.PHONY: help setup test lint format characters character docs bench clean

help:
	@echo "make setup        create .venv and install egoavatar with pinned dependencies (+studio, dev)"
	@echo "make test         run the test suite (what CI runs)"
	@echo "make lint         ruff"
	@echo "make characters   rebuild the committed character files of s1, s2, s3 (needs anny)"
	@echo "make docs         regenerate generated docs (docs/SKELETON.md)"

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(PIP) install --upgrade pip==26.3

# torch first, from the pinned CPU wheel this machine carries, so nothing pulls a CUDA build.
$(VENV)/.installed: pyproject.toml | $(BIN)/python
	$(PIP) install torch==2.13.0
	$(PIP) install -e '.[studio,dev]'
	touch $@

setup: $(VENV)/.installed
	@$(BIN)/egoavatar --help > /dev/null && echo "egoavatar installed in $(VENV)"

test: setup
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q

lint: setup
	$(BIN)/ruff check .

format: setup
	$(BIN)/ruff format egoavatar tests

character: setup
	$(BIN)/egoavatar character build --subject $(SUBJECT)

characters: setup
	for s in $(SUBJECTS); do $(BIN)/egoavatar character build --subject $$s || exit 1; done

docs: setup
	$(BIN)/egoavatar character dof-table --out docs/SKELETON.md

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache

bench: setup
	$(BIN)/python benchmarks/bench_character.py
