#!/bin/bash
# Submission entry point: nuPlan's submission planner server with planner=$TE_PLANNER_PRESET (default
# te_gameformer_synth14), on port $SUBMISSION_CONTAINER_PORT (the compose file's .env), maps under
# $NUPLAN_DATA_ROOT/maps. Mirrors the devkit's nuplan/entrypoint_submission.sh; only the planner and the Hydra search
# path differ. `te-planner submission-check` starts the same command (nuplan_te_planner/devkit/submission_check.py,
# server_command) outside Docker; tests/test_devkit_submission.py checks that the two agree.
set -uox pipefail

[ -d "/mnt/data" ] && cp -r /mnt/data/nuplan-v1.1/maps/* "$NUPLAN_MAPS_ROOT"

conda run -n nuplan --no-capture-output python -u /nuplan_devkit/nuplan/planning/script/run_submission_planner.py \
  output_dir=/tmp/ \
  planner="${TE_PLANNER_PRESET:-te_gameformer_synth14}" \
  "hydra.searchpath=[file://${TE_PLANNER_HOME:-/te_planner}/config, pkg://nuplan.planning.script.config.common, pkg://nuplan.planning.script.experiments]"
