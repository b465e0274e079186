#!/bin/bash
# Submission entry point: nuPlan's submission planner server with planner=$TE_PLANNER_PRESET (default te_gameformer).
# Mirrors the devkit's nuplan/entrypoint_submission.sh; only the planner and the Hydra search path differ.
set -uox pipefail

[ -d "/mnt/data" ] && cp -r /mnt/data/nuplan-v1.1/maps/* "$NUPLAN_MAPS_ROOT"

conda run -n nuplan --no-capture-output python -u /nuplan_devkit/nuplan/planning/script/run_submission_planner.py \
  output_dir=/tmp/ \
  planner="${TE_PLANNER_PRESET:-te_gameformer}" \
  "hydra.searchpath=[file://${TE_PLANNER_HOME:-/te_planner}/config, pkg://nuplan.planning.script.config.common, pkg://nuplan.planning.script.experiments]"
