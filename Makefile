# tacpat: every target sets up the virtual environment it needs.
SHELL := /bin/bash
VENV := .venv
PY := $(VENV)/bin/python
export PREFECT_SERVER_ANALYTICS_ENABLED := false
export MPLBACKEND := Agg

.PHONY: demo test bench lint clean venv

$(VENV)/.installed: requirements.lock pyproject.toml scripts/bootstrap.sh
	@bash scripts/bootstrap.sh

venv: $(VENV)/.installed

demo: $(VENV)/.installed
	$(VENV)/bin/tacpat demo --out out/demo

test: $(VENV)/.installed
	$(PY) -m pytest -n 2 -q

bench: $(VENV)/.installed
	$(PY) -m tacpat.bench

lint: $(VENV)/.installed
	$(VENV)/bin/ruff check tacpat tasks flows tests

clean:
	rm -rf $(VENV) out .pytest_cache

# Regenerate the pinned lock file after changing dependencies in pyproject.toml.
lock: $(VENV)/.installed
	$(VENV)/bin/uv pip compile pyproject.toml --extra dev --python-version 3.11 \
	  --python-platform x86_64-manylinux_2_35 -o requirements.lock

# The paper's experiments in the simulated cell (docs/experiments.md); results in out/experiments.
.PHONY: experiments
experiments: $(VENV)/.installed
	$(VENV)/bin/tacpat experiment table1 --trials 1000 --seed 0
	$(VENV)/bin/tacpat experiment table2 --seed 0 --repeats 5
	$(VENV)/bin/tacpat experiment pack --seed 0 --runs 20
