# Installs into the active Python (the environment that holds nuplan-devkit, if any): no private venv.
PYTHON ?= python3
# The CPU build that installs from this machine's disk; a plain `pip install torch` would pull a multi-GB CUDA build.
TORCH_SPEC ?= torch==2.13.0

.PHONY: install test lint bench demo nuplan

install:
	@$(PYTHON) -c "import torch" 2>/dev/null || $(PYTHON) -m pip install "$(TORCH_SPEC)"
	$(PYTHON) -m pip install -e ".[dev,viz]"

test:
	$(PYTHON) -m pytest -q

lint:
	$(PYTHON) -m ruff check .

bench:
	$(PYTHON) -m nuplan_te_planner.benchmarks.model_bench
	$(PYTHON) -m nuplan_te_planner.benchmarks.planner_bench

# The project's main job: the TE planner on one scenario of each Synth14 type in all three challenges, then pictures.
demo:
	$(PYTHON) -m nuplan_te_planner.cli simulate --planner te_planner --scenarios-per-type 1 --seed 0 --workers 2 --out results/demo
	$(PYTHON) -m nuplan_te_planner.cli render --type waiting_for_pedestrian_to_cross --seed 0 --out results/demo/pictures

# The TE planner on Synth14 through nuPlan's own run_simulation, all three challenges (needs nuplan-devkit installed).
nuplan:
	$(PYTHON) -m nuplan_te_planner.cli nuplan --challenge all --out results/nuplan worker=sequential
