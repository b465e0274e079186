# Installs into the active Python (the environment that holds nuplan-devkit, if any): no private venv.
PYTHON ?= python3
# The CPU build that installs from this machine's disk; a plain `pip install torch` would pull a multi-GB CUDA build.
TORCH_SPEC ?= torch==2.13.0

.PHONY: install test lint bench demo nuplan train

# A GameFormer-Planner state dict for the demo and the nuPlan runs (empty: random weights), e.g. the one `make train` writes
CHECKPOINT ?=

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
	$(PYTHON) -m nuplan_te_planner.cli simulate --planner te_planner --scenarios-per-type 1 --seed 0 --workers 2 --out results/demo $(if $(CHECKPOINT),--checkpoint $(CHECKPOINT))
	$(PYTHON) -m nuplan_te_planner.cli render --type waiting_for_pedestrian_to_cross --seed 0 --out results/demo/pictures $(if $(CHECKPOINT),--checkpoint $(CHECKPOINT))

# The TE planner on Synth14 through nuPlan's own run_simulation, all three challenges (needs nuplan-devkit installed).
nuplan:
	$(if $(CHECKPOINT),TE_GAMEFORMER_CHECKPOINT=$(abspath $(CHECKPOINT))) $(PYTHON) -m nuplan_te_planner.cli nuplan --challenge all --out results/nuplan worker=sequential

# GameFormer trained by imitation on Synth14 (training seeds 1000-1029, validation 900-902; the demo evaluates seed 0):
# a short CPU recipe, 700 steps of 32 (about 60 min on 2 cores); writes checkpoints/synth14_gameformer.pth.
# A demonstration of the pipeline, not a nuPlan-grade model (README, section Training).
train:
	$(PYTHON) -m nuplan_te_planner.cli dataset --out results/train_data/train --seeds 1000 30 --stride 5
	$(PYTHON) -m nuplan_te_planner.cli dataset --out results/train_data/valid --seeds 900 3 --stride 10
	$(PYTHON) -m nuplan_te_planner.cli train --train results/train_data/train --valid results/train_data/valid \
		--out results/train_synth14 --epochs 7 --max-steps-per-epoch 100 --lr 3e-4 --lr-milestones 4 6 \
		--zero-init-plan-output --control-bound-weight 1.0
	cp results/train_synth14/best.pth checkpoints/synth14_gameformer.pth
