# Recorded logs (ScenarioNet ScenarioDescription .pkl, CommonRoad .xml) served to nuPlan's run_simulation over
# exported GeoPackage maps. nuPlan refuses builders other than its own unless NUPLAN_SIMULATION_ALLOW_ANY_BUILDER=1.
# te-planner nuplan --scenario-builder reallogs scenario_builder.data_root=/path/to/logs
_target_: nuplan_te_planner.devkit.scenario.RealLogScenarioBuilder
_convert_: 'all'

data_root: ${oc.env:TE_REALLOGS_ROOT,???}   # folder(s) of logs, comma-separated; searched recursively
maps_root: ${oc.env:TE_REALLOGS_MAPS_ROOT,${output_dir}/reallog_maps}   # one GeoPackage per log is written here
min_future_s: 0.5                    # expert log needed after the last iteration (8.0 for open_loop_boxes)
egos_per_log: 1                      # scenarios per log: the logged ego first, then the longest-observed vehicles

defaults:
  - vehicle_parameters: nuplan_vehicle_parameters
