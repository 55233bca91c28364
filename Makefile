# The few targets a newcomer needs. `make demo` and `make test` each set up .venv themselves.
SHELL := /bin/bash
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# the benchmark targets: started_at lets the report rules state the workflow's wall time
SNAKEMAKE := $(VENV)/bin/snakemake -s Snakefile --cores 2 --config started_at=$$(date +%s)
export OMP_NUM_THREADS ?= 2
export PIPELINE_NO_PROGRESS ?= $(if $(CI),1,0)

.PHONY: help setup demo test lint fmt docs bench bench-real paper paper-localization paper-verify paper-all paper-small paper-navigation sensitivity clean

help:
	@echo "make demo         set up .venv, generate a small world, build its map, evaluate, localize"
	@echo "make test         set up .venv and run lint + the test suite"
	@echo "make lint         ruff, snakefmt --check, snakemake --lint"
	@echo "make bench        benchmarks (results in reports/bench/)"
	@echo "make bench-real   this pipeline beside COLMAP exhaustive on ../shared/data (reports/bench/real.md)"
	@echo "make paper-small  reduced paper benchmark (about 20 min); make paper: the full mapping benchmark"
	@echo "make paper-localization  the localization benchmark; make paper-all: both"
	@echo "make paper-verify the verified likelihood on the ten worlds' node paths (about 2 h)"
	@echo "make sensitivity  hyperparameter sensitivity on the paper-small worlds"
	@echo "make paper-navigation  BASS closed-loop navigation on the ten worlds (reports/navigation)"

setup: $(STAMP)

# System packages (open3d needs libusb at import time), then the locked Python environment.
$(STAMP): requirements.lock pyproject.toml scripts/setup.sh
	bash scripts/setup.sh "$(PYTHON)" "$(VENV)"
	@touch $(STAMP)

demo: $(STAMP)
	$(PY) -m pipeline demo --out data/demo

test: $(STAMP)
	bash scripts/test.sh

lint: $(STAMP)
	$(VENV)/bin/ruff check pipeline tests benchmarks
	$(VENV)/bin/ruff format --check pipeline tests benchmarks
	$(VENV)/bin/snakefmt --check Snakefile workflows/
	cd $$(mktemp -d) && $(CURDIR)/$(VENV)/bin/snakemake -s $(CURDIR)/Snakefile --configfile $(CURDIR)/workflows/config/demo.yaml --lint

fmt: $(STAMP)
	$(VENV)/bin/ruff format pipeline tests benchmarks
	$(VENV)/bin/ruff check --fix pipeline tests benchmarks
	$(VENV)/bin/snakefmt Snakefile workflows/

docs: $(STAMP)
	$(PY) -m pipeline.artifacts > docs/schemas.md

bench: $(STAMP)
	bash scripts/bench.sh

bench-real: $(STAMP)
	$(PY) -m benchmarks.bench_real

# --forcerun: the reports are committed, so without it Snakemake would call them up to date and
# build none of the runs behind them; forcing the report rules makes it build (or reuse) every run.
paper-small: $(STAMP)
	$(SNAKEMAKE) --configfile workflows/config/paper-small.yaml --forcerun paper -- paper

sensitivity: $(STAMP)
	$(SNAKEMAKE) --configfile workflows/config/sensitivity.yaml --forcerun paper -- paper

# make paper: the mapping tables (reports/paper); make paper-localization: the localization tables
# (reports/localization/paper, on the same RAVEL maps, built or reused); make paper-all: both.
paper: $(STAMP)
	$(SNAKEMAKE) --configfile workflows/config/paper.yaml --forcerun paper -- paper

paper-localization: $(STAMP)
	$(SNAKEMAKE) --configfile workflows/config/paper.yaml --forcerun localization_report -- localization_report

# make paper-navigation: BASS rollouts on the ten worlds' RAVEL maps (data/paper, built or reused) ->
# reports/navigation/results.md; workflows/config/navigation-small.yaml is the reduced run shown there.
paper-navigation: $(STAMP)
	$(SNAKEMAKE) --configfile workflows/config/navigation.yaml --forcerun navigation_report -- navigation_report

# make paper-verify: the verified likelihood on the ten worlds' node paths
# (reports/localization/verify-ten-w100, on the maps of make paper, built or reused; ~2 h once they exist).
paper-verify: $(STAMP)
	$(SNAKEMAKE) --configfile workflows/config/verify-ten.yaml --forcerun localization_report -- localization_report

paper-all: $(STAMP)
	$(SNAKEMAKE) --configfile workflows/config/paper.yaml --forcerun paper localization_report -- paper localization_report

clean:
	rm -rf data/demo .snakemake .pytest_cache
