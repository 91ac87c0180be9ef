# ilctrack. `make help` lists the targets; `make reproduce-paper` and `make test` set
# everything up on a fresh machine (a .venv with the project and its test tools).
SHELL := /bin/bash
.DEFAULT_GOAL := help
.DELETE_ON_ERROR:

PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
ILC := $(BIN)/ilctrack
PAPER := results/paper
PAPER_STAMP := $(PAPER)/.made
SRC := $(shell find ilctrack -name '*.py') pyproject.toml
CONFIGS := configs/dc.yaml configs/mpc.yaml configs/ilc_qp.yaml configs/ilc_lqr.yaml configs/ilc_mf.yaml
# One BLAS thread: on this shared 2-core machine multithreaded OpenBLAS made the paper
# 1.3-1.6x slower and small Riccati/QP solves up to 10x slower (measured; bench.json
# records the settings it ran with). Override on the command line: make BLAS_THREADS=2 ...
BLAS_THREADS ?= 1
export OPENBLAS_NUM_THREADS := $(BLAS_THREADS)
export OMP_NUM_THREADS := $(BLAS_THREADS)
export MKL_NUM_THREADS := $(BLAS_THREADS)

.PHONY: help venv test test-all lint bench bench-sweep reproduce-paper docs-figures real-conditions-figures mpc-figures clean

help: ## list the targets, and the paper's figures each file target makes
	@awk 'BEGIN {FS = ":.*## "} /^[a-zA-Z0-9_-]+:.*## / {printf "  %-36s %s\n", $$1, $$2}' $(MAKEFILE_LIST)
	@echo "paper files (make reproduce-paper makes them all):"
	@awk '/^# (Fig|Table|Eq)/ {c = substr($$0, 3)} /^\$$\(PAPER\)\/[^:]+:/ {t = $$1; sub(":$$", "", t); sub("\\$$\\(PAPER\\)", "$(PAPER)", t); printf "  %-36s %s\n", t, c}' $(MAKEFILE_LIST)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev,sweep]'
	touch $@

venv: $(STAMP) ## create .venv and install ilctrack with its test tools

# Off CI, `make test` leaves out the tests marked slow (under 5 minutes on 2 cores); CI
# (CI=true, as .ci/run runs) and `make test-all` run every test.
FAST := $(if $(CI),,-m "not slow")

test: $(STAMP) ## run the test suite (every test on CI; the slow ones only with test-all)
	$(BIN)/python -m pytest --hypothesis-show-statistics $(FAST)

test-all: $(STAMP) ## run every test, the slow ones included
	$(BIN)/python -m pytest --hypothesis-show-statistics

lint: $(STAMP) ## ruff: lint and format check
	$(BIN)/ruff check . && $(BIN)/ruff format --check .

bench: $(STAMP) bench-sweep ## benchmarks; results in results/bench/bench.json and bench.md
	$(BIN)/python benchmarks/bench.py --out results/bench/bench.json

bench-sweep: $(STAMP) ## sweep points/s on 1 and 2 local Dask workers; results/bench_sweep.json
	$(BIN)/python benchmarks/bench_sweep.py --out results/bench_sweep.json

# Fig. 3: the reference and the direct-collocation path against time (paper section 3.2).
$(PAPER)/fig3_collocation.png: configs/dc.yaml $(SRC) | $(STAMP)
	$(ILC) figure fig3 $< --out $@

# Fig. 4: the MPC trajectory against the reference (paper section 3.1).
$(PAPER)/fig4_mpc.png: configs/mpc.yaml $(SRC) | $(STAMP)
	$(ILC) figure fig4 $< --out $@

# Fig. 5: tracking error over iterations, ILC-QP (paper section 3.3).
$(PAPER)/fig5_ilc_qp.png: configs/ilc_qp.yaml $(SRC) | $(STAMP)
	$(ILC) figure fig5 $< --out $@

# Fig. 6: tracking error over iterations, ILC-LQR (paper section 3.3).
$(PAPER)/fig6_ilc_lqr.png: configs/ilc_lqr.yaml $(SRC) | $(STAMP)
	$(ILC) figure fig6 $< --out $@

# Fig. 7: tracking error over iterations, ILC-MF (paper section 3.4).
$(PAPER)/fig7_ilc_mf.png: configs/ilc_mf.yaml $(SRC) | $(STAMP)
	$(ILC) figure fig7 $< --out $@

# Table 1: the performance comparison, measured, with an ILC-MF row (paper section 4.1).
$(PAPER)/table1.md: configs/mpc.yaml configs/ilc_qp.yaml configs/ilc_lqr.yaml configs/ilc_mf.yaml $(SRC) | $(STAMP)
	$(ILC) figure table1 $(filter %.yaml,$^) --out $@

# Eq. 47: the contraction criterion for the paper's plant and model (paper section 4.2).
$(PAPER)/contraction.json: configs/ilc_lqr.yaml $(SRC) | $(STAMP)
	$(ILC) check-contraction $< --json > $@

PAPER_FILES := $(PAPER)/fig3_collocation.png $(PAPER)/fig4_mpc.png $(PAPER)/fig5_ilc_qp.png \
	$(PAPER)/fig6_ilc_lqr.png $(PAPER)/fig7_ilc_mf.png $(PAPER)/table1.md $(PAPER)/contraction.json

# All of them at once (what reproduce-paper does): one process runs each experiment once
# and draws every file from the stored results (ilctrack.paper.figures.make_paper). The file
# targets above remake one file each, with the ilctrack command a reader would type.
$(PAPER_STAMP): $(CONFIGS) $(SRC) | $(STAMP)
	$(BIN)/python -m ilctrack.paper.figures $(PAPER) $(CONFIGS) > /dev/null
	touch $@

reproduce-paper: $(PAPER_STAMP) ## regenerate every paper figure and table into results/paper/
	@echo "paper figures and tables in $(PAPER)/:"; ls -1 $(PAPER)

real-conditions-figures: $(STAMP) ## the figures and numbers of the README's "learning under real conditions"
	$(BIN)/python docs/figures/real_conditions.py

mpc-figures: $(STAMP) ## the tables and figures of the README's "MPC that copes with mismatch"
	$(BIN)/python docs/figures/mpc_copes.py

docs-figures: reproduce-paper ## copy the paper figures into docs/figures/ for the README
	mkdir -p docs/figures
	cp $(PAPER)/*.png docs/figures/
	cp $(PAPER)/table1.md $(PAPER)/contraction.json docs/figures/

clean: ## remove results (keeps .venv)
	find results -mindepth 1 ! -name .gitkeep -exec rm -rf {} +
