# tacpat: every target sets up the virtual environment it needs.
SHELL := /bin/bash
VENV := .venv
PY := $(VENV)/bin/python
export PREFECT_SERVER_ANALYTICS_ENABLED := false
export MPLBACKEND := Agg

.PHONY: demo test bench lint clean venv serve reliability

$(VENV)/.installed: requirements.lock pyproject.toml scripts/bootstrap.sh
	@bash scripts/bootstrap.sh

venv: $(VENV)/.installed

demo: $(VENV)/.installed
	$(VENV)/bin/tacpat demo --out out/demo

test: $(VENV)/.installed
	$(PY) -m pytest -n 2 -q

bench: $(VENV)/.installed
	$(PY) -m tacpat.bench

# Fault campaigns at full size (KILLS SIGKILLs per flow, default 50; seeds recorded) plus every
# other reliability test; long, so outside `make test` (which runs 3 kills per flow).
reliability: $(VENV)/.installed
	rm -rf out/reliability
	TACPAT_RELIABILITY_KILLS=$${KILLS:-50} TACPAT_RELIABILITY_PACK_KILLS=$${PACK_KILLS:-50} \
	  TACPAT_RELIABILITY_REPORT=out/reliability $(PY) -m pytest tests/reliability -q -s -n 2
	$(PY) scripts/reliability_table.py out/reliability

lint: $(VENV)/.installed
	$(VENV)/bin/ruff check tacpat tasks flows tests

clean:
	rm -rf $(VENV) out .pytest_cache

# Regenerate the pinned lock file after changing dependencies in pyproject.toml.
lock: $(VENV)/.installed
	$(VENV)/bin/uv pip compile pyproject.toml --extra dev --python-version 3.11 \
	  --python-platform x86_64-manylinux_2_35 -o requirements.lock

# A local Prefect server (UI on http://127.0.0.1:4200) serving the line's three deployments
# (prefect.yaml, nightly schedule included) until Ctrl-C; docs/flows.md.
serve: $(VENV)/.installed
	bash flows/serve.sh

# The paper's experiments in the simulated cell (docs/experiments.md); results in out/experiments.
.PHONY: experiments
experiments: $(VENV)/.installed
	$(VENV)/bin/tacpat experiment table1 --trials 1000 --seed 0
	$(VENV)/bin/tacpat experiment table2 --seed 0 --repeats 5
	$(VENV)/bin/tacpat experiment pack --seed 0 --runs 20
