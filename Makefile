# Installs into the active Python (the environment that holds nuplan-devkit, if any): no private venv.
PYTHON ?= python3
# The CPU build that installs from this machine's disk; a plain `pip install torch` would pull a multi-GB CUDA build.
TORCH_SPEC ?= torch==2.13.0

.PHONY: install test lint bench fuzz demo nuplan submission-check train reallogs reallogs-check synth14-seeds

# A GameFormer-Planner state dict for the demo and the nuPlan runs (empty: the shipped checkpoints/synth14_gameformer.pth;
# random: random weights)
CHECKPOINT ?=
# The demo runs the shipped checkpoint with the options it runs best with (te-planner's --preset synth14: its calibrated
# gate, hedged forecasts, the plan head and centre lines as candidates, PDM-Hybrid's output); DEMO_OPTIONS overrides
# them, e.g. DEMO_OPTIONS="--thresholds 30,28 --forecast-mode most_likely --candidate-sources ego_modes"
DEMO_OPTIONS ?=
# make fuzz: hypothesis's seed (another seed, other cases)
FUZZ_SEED ?= 0
# make reallogs / reallogs-check: the recorded logs (ScenarioNet .pkl, CommonRoad .xml; folders searched recursively)
REALLOGS ?= ../shared/reallogs
# make train: minutes per piece (empty: to the end); run it again to continue where it stopped
MINUTES ?=
TRAIN_RUN ?= results/train_synth14

install:
	@$(PYTHON) -c "import torch" 2>/dev/null || $(PYTHON) -m pip install "$(TORCH_SPEC)"
	$(PYTHON) -m pip install -e ".[dev,viz]"

test:
	$(PYTHON) -m pytest -q

lint:
	$(PYTHON) -m ruff check .

# The fuzz suite's long profile: thousands of mutated Synth14 scenes through the planner step (make test runs a
# fast profile of it); prints the cases per mutation and the step times.
fuzz:
	$(PYTHON) -m pytest -q -p no:logging tests/test_fuzz.py --hypothesis-profile=fuzz --hypothesis-seed=$(FUZZ_SEED)

bench:
	$(PYTHON) -m nuplan_te_planner.benchmarks.model_bench
	$(PYTHON) -m nuplan_te_planner.benchmarks.planner_bench
	$(PYTHON) -m nuplan_te_planner.benchmarks.train_bench

# The project's main job: the TE planner on one scenario of each Synth14 type in all three challenges, then pictures.
demo:
	$(PYTHON) -m nuplan_te_planner.cli simulate --planner te_planner --scenarios-per-type 1 --seed 0 --workers 2 --preset synth14 $(DEMO_OPTIONS) --out results/demo $(if $(CHECKPOINT),--checkpoint $(CHECKPOINT))
	$(PYTHON) -m nuplan_te_planner.cli render --type waiting_for_pedestrian_to_cross --seed 0 --preset synth14 $(DEMO_OPTIONS) --out results/demo/pictures $(if $(CHECKPOINT),--checkpoint $(CHECKPOINT))

# Synth14's held-out evaluation seeds (never trained, calibrated or tuned on): one scenario per type and seed, all
# three challenges, the per-seed table and the worst scenario per type (results/seeds_<SEEDS>/); PLANNER=expert_replay
# or idm_follower for the reference rows.
SEEDS ?= 2-11
PLANNER ?= te_planner
synth14-seeds:
	$(PYTHON) -m nuplan_te_planner.cli simulate --planner $(PLANNER) $(if $(filter te_planner,$(PLANNER)),--preset synth14 $(DEMO_OPTIONS)) --seeds $(SEEDS) --workers 2 --quiet --out results/seeds_$(subst -,_,$(SEEDS))_$(PLANNER) $(if $(CHECKPOINT),--checkpoint $(CHECKPOINT))

# The TE planner (shipped checkpoint, its recorded-log preset: the Synth14 options, the gate calibrated on recorded
# frames) on every scenario of the recorded logs in $(REALLOGS), all three challenges, leaderboards per source and
# per log file (results/reallogs/).
reallogs:
	$(PYTHON) -m nuplan_te_planner.cli simulate --suite reallogs --data $(REALLOGS) --planner te_planner --preset reallogs --workers 2 --quiet $(DEMO_OPTIONS) --out results/reallogs $(if $(CHECKPOINT),--checkpoint $(CHECKPOINT))

# The slower check on every file of $(REALLOGS): each imports or is skipped with a reason, imports are deterministic,
# the expert replay drives every scenario as the expert (tests/test_reallogs_full.py; make test leaves it out).
reallogs-check:
	TE_REALLOGS=$(abspath $(REALLOGS)) $(PYTHON) -m pytest -q tests/test_reallogs_full.py

# The TE planner on Synth14 through nuPlan's own run_simulation, all three challenges (needs nuplan-devkit installed).
nuplan:
	$(if $(CHECKPOINT),TE_GAMEFORMER_CHECKPOINT=$(if $(filter random,$(CHECKPOINT)),random,$(abspath $(CHECKPOINT)))) $(PYTHON) -m nuplan_te_planner.cli nuplan --challenge all --planner te_gameformer_synth14 --out results/nuplan worker=sequential

# The leaderboard's path: nuPlan's submission server (the image's entry point) and RemotePlanner over gRPC on
# localhost, Synth14 seed 0 in all three challenges, compared with an in-process run (needs nuplan-devkit, grpcio,
# docker; docs/nuplan.md). Prints the per-scenario table and the step times; fails unless every score is equal.
submission-check:
	$(PYTHON) -m nuplan_te_planner.cli submission-check --challenge all --seed 0 --out results/submission_check

# Stage 1 of the shipped checkpoint's recipe (checkpoints/MODEL_CARD.md lists the two stages after it, each from the
# last one's weights with --init): Synth14 samples (training seeds 1000-1199, validation 900-909; the suite evaluates
# seeds 0..), then the resumable training run; `make train MINUTES=60` trains for an hour and stops cleanly, `make
# train` again continues it. Then: te-planner export-checkpoint $(TRAIN_RUN)/best.pth ...
train:
	$(PYTHON) -m nuplan_te_planner.cli dataset --out results/train_data/train --seeds 1000 200 --stride 10 --workers 2
	$(PYTHON) -m nuplan_te_planner.cli dataset --out results/train_data/valid --seeds 900 10 --stride 20 --workers 2
	if [ -f $(TRAIN_RUN)/train_state.pt ]; then \
		$(PYTHON) -m nuplan_te_planner.cli train --resume $(TRAIN_RUN) $(if $(MINUTES),--max-minutes $(MINUTES)); \
	else \
		$(PYTHON) -m nuplan_te_planner.cli train --train results/train_data/train --valid results/train_data/valid \
			--out $(TRAIN_RUN) --batch-size 32 --lr 5e-4 --warmup-steps 300 --max-steps-per-epoch 500 --epochs 40 \
			--lr-milestones 24 30 35 --zero-init-plan-output --control-bound-weight 1.0 --dropout 0 \
			--validate-every-steps 250 --checkpoint-every-steps 100 --seed 17 --bucket-batches 32 \
			$(if $(MINUTES),--max-minutes $(MINUTES)); \
	fi
