# The obvious targets. `make test` is what CI runs (.ci/run); `make run` is the main job.
VENV ?= .venv
PYTHON ?= python3
BIN := $(VENV)/bin
# The CPU wheel of torch, installed before anything else: an unpinned torch pulls a multi-GB CUDA build.
TORCH_PIN ?= torch==2.13.0
# Where that wheel comes from: empty = pip's configuration (on this project's machines, a local CPU wheel).
# Elsewhere on Linux use TORCH_INDEX=https://download.pytorch.org/whl/cpu, or PyPI's default build is CUDA.
TORCH_INDEX ?=
# The check tools (ruff, mypy, pytest, Sphinx, ...) at exact versions, so that `make test` gives the same verdict
# on every machine; the runtime dependencies stay ranges (pyproject.toml). INSTALL_OPTS: pip's options for the
# project's install. `make check-latest` drops the pins and upgrades everything in a venv of its own.
CHECK_TOOLS := constraints/check-tools.txt
INSTALL_OPTS ?= -c $(CHECK_TOOLS)
LATEST_VENV ?= .venv-latest

.PHONY: setup run test check-latest lint format typecheck pytest docs slow results fig4-all clean

# The project's install names the torch pin again, so that no upgrade (check-latest's) replaces the CPU wheel.
$(BIN)/.installed: pyproject.toml $(CHECK_TOOLS)
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q $(if $(TORCH_INDEX),--index-url $(TORCH_INDEX)) $(TORCH_PIN)
	$(BIN)/python -m pip install -q $(INSTALL_OPTS) "$(TORCH_PIN)" -e ".[tests,docs]"
	touch $@

setup: $(BIN)/.installed

run: setup
	$(BIN)/sb3-kreg train

lint: setup
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: setup
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

typecheck: setup
	$(BIN)/mypy

pytest: setup
	$(BIN)/python -m pytest -q

# Sphinx with warnings as errors, so a broken page or docstring fails CI.
docs: setup
	$(BIN)/sphinx-build -W --keep-going -q -b html docs docs/_build/html

test: lint typecheck docs pytest

# `make test` in a fresh $(LATEST_VENV) with the newest release of every dependency and check tool (torch
# kept at its pin), to find a release that breaks the checks before it reaches the pins.
check-latest:
	rm -rf $(LATEST_VENV)
	$(MAKE) test VENV=$(LATEST_VENV) INSTALL_OPTS="--upgrade --upgrade-strategy eager"

# The studies at the CPU budget (resumable: rerun to continue), then their small result files into results/
# for committing: `make STUDY` runs `sb3-kreg sweep` of the experiment, with its options below, then
# `sb3-kreg collect runs/<experiment>-cpu results/<experiment>-cpu --finished`. fig2-td3 (not in the paper): fig2's
# reference and λ = 0.1 arms with KRegTD3; fig2-strong: fig2's transfer with the strong original-mass prior and
# a pre-registered analysis; priors-from-anywhere: the heuristic walker as prior knowledge, three ways
# (docs/priors.md); keep-prior-screen, keep-prior-critic-screen: the remedies for forgetting the prior, keep-prior:
# the confirmatory study of the screens' pick
# (docs/finetuning.md); fig2-population(-float32): Fig. 2's reference and λ = 0.1 arms trained as populations
# (bf16; float32 with the compiled update), to compare with the single runs of fig2-cpu (docs/results.md,
# "Population training").
# fig4: Fig. 4 at the CPU budget scores Fig. 2's reference and λ = 0.1 runs (the fig4 experiment's cpu preset
# would train the very same runs), so it trains only those two arms of the Fig. 2 sweep.
STUDIES := fig2 fig3 fig2-td3 fig2-strong priors-from-anywhere keep-prior-screen keep-prior-critic-screen keep-prior \
	fig2-population fig2-population-float32 fig4
EXPERIMENT_fig4 := fig2
SWEEP_OPTS_fig4 := --arms reference kreg-0.1
SWEEP_OPTS_fig2-population := --backend population --population-size 5
SWEEP_OPTS_fig2-population-float32 := $(SWEEP_OPTS_fig2-population) --compile
experiment = $(or $(EXPERIMENT_$@),$@)
.PHONY: $(STUDIES)

# On a machine without the run folders, the finished runs of the committed results are restored first, so that
# only the others are trained; not for the studies with a robustness step (NO_RESTORE), which scores every
# run's model, and a restored run has none. TIME_LIMIT=2h50m: the sweep is done by then (sweep --time-limit);
# a sweep that left work for later (exit status 4) is collected too (its finished runs: collect --finished), and
# make then exits with its status 4 (Error 4): rerun the target to go on.
# USE_ALL_TIME=1 with TIME_LIMIT: start runs expected to end after the limit too (sweep --use-all-time).
# SEEDS="10 11 12": those seeds in place of the preset's (a later stage of a staged study, e.g. fig2-strong).
NO_RESTORE := fig2 fig4
$(STUDIES): setup
	$(if $(filter $@,$(NO_RESTORE)),,if ls results/$(experiment)-cpu/*/seed-*/done > /dev/null 2>&1; then \
		$(BIN)/sb3-kreg restore results/$(experiment)-cpu runs/$(experiment)-cpu; fi)
	status=0; $(BIN)/sb3-kreg sweep $(experiment) --jobs 2 $(SWEEP_OPTS_$@) \
		$(if $(TIME_LIMIT),--time-limit $(TIME_LIMIT)) $(if $(USE_ALL_TIME),--use-all-time) $(if $(SEEDS),--seeds $(SEEDS)) || status=$$?; \
	if [ $$status -ne 0 ] && [ $$status -ne 4 ]; then exit $$status; fi; \
	$(BIN)/sb3-kreg collect runs/$(experiment)-cpu results/$(experiment)-cpu --finished && exit $$status

# Fig. 4 for every finished run of Fig. 2's reference and λ = 0.1 arms (not one picked policy per arm), averaged
# per arm (runs/fig4-all/robustness.{csv,png,md}), then its CSV into results/fig4-cpu.
FIG4_RUNS = $(sort $(wildcard runs/fig2-cpu/reference/seed-*/done runs/fig2-cpu/kreg-0.1/seed-*/done))
fig4-all: setup
	$(if $(FIG4_RUNS),,$(error no finished reference or kreg-0.1 run in runs/fig2-cpu: run make fig4 first))
	$(BIN)/sb3-kreg robustness $(FIG4_RUNS:done=final_model.zip) --jobs 2 --output runs/fig4-all
	$(BIN)/sb3-kreg collect runs/fig4-all results/fig4-cpu

# Every figure and table of docs/results.md and docs/finetuning.md, from the committed result files alone
# (finished runs only; the second report uses a 0.5 threshold, which a CPU budget can reach, beside the
# paper's): the results folders REPORTED (those present), the keep-prior SCREENS, the arms COMPARED directly
# (folder:arm:other) and the POPULATIONS reruns against fig2-cpu. It stops at the first command that fails.
REPORTED := $(wildcard $(patsubst %,results/%-cpu,fig2 fig3 fig2-td3 fig2-strong priors-from-anywhere \
	fig2-population fig2-population-float32))
COMPARED := fig2-cpu:kreg-0.01:kreg-0.1 fig2-cpu:kreg-0.1:reference fig2-cpu:kreg-1:reference \
	fig3-cpu:kreg-0.1:reference fig3-cpu:demonstrations:kreg-0.1
POPULATIONS := $(wildcard results/fig2-population-cpu results/fig2-population-float32-cpu)
# The keep-prior screens' figures and reports (docs/finetuning.md): their threshold is the prior's own level.
SCREENS := $(wildcard results/keep-prior-screen-cpu results/keep-prior-critic-screen-cpu)
# The confirmatory study (its registered analysis in the report), once it has runs.
CONFIRMED := $(wildcard results/keep-prior-cpu/*/seed-*/done)
# A staged study's figures and reports are of the seeds of the look the docs describe (LOOK_<folder>), so that
# runs of the next stage committed as they finish change nothing there before that look.
LOOK_fig2-strong-cpu := --seeds 0 1 2 3 4 5 6 7 8 9 10 11 12 13 14 15 16 17 18 19
results: setup
	set -e; $(foreach root,$(REPORTED),\
		$(BIN)/sb3-kreg plot $(root) --finished $(LOOK_$(notdir $(root))); \
		$(BIN)/sb3-kreg report $(root) --finished $(LOOK_$(notdir $(root))); \
		$(BIN)/sb3-kreg report $(root) --finished $(LOOK_$(notdir $(root))) --threshold 0.5 \
			--output $(root)/report-threshold-0.5.md;)
	set -e; for root in $(SCREENS); do $(BIN)/sb3-kreg plot $$root --finished; $(BIN)/sb3-kreg report $$root --finished; done
	$(if $(CONFIRMED),$(BIN)/sb3-kreg plot results/keep-prior-cpu --finished && $(BIN)/sb3-kreg report results/keep-prior-cpu --finished)
	if [ -d results/fig4-cpu ]; then $(BIN)/sb3-kreg plot results/fig4-cpu && $(BIN)/sb3-kreg report results/fig4-cpu; fi
	set -e; for triple in $(COMPARED); do set -- $$(echo $$triple | tr : ' '); \
		$(BIN)/python scripts/compare_arms.py results/$$1 $$2 $$3 --finished --output results/$$1/compare-$$2-$$3.md; \
	done
	set -e; for root in $(POPULATIONS); do $(BIN)/python scripts/compare_sweeps.py $$root results/fig2-cpu \
		--arms reference kreg-0.1 --margin 0.10 --output $$root/compare-fig2-cpu.md; done
	$(BIN)/python scripts/interval_widths.py results/fig2-cpu results/fig3-cpu --output results/interval-widths.md
	$(BIN)/python scripts/plot_probe.py

slow: setup
	$(BIN)/python -m pytest -q -m slow

clean:
	rm -rf $(VENV) $(LATEST_VENV) .pytest_cache .mypy_cache .ruff_cache build *.egg-info
