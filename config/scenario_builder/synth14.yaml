# Synth14: the built-in scenario suite served to nuPlan's run_simulation over exported GeoPackage maps.
# nuPlan refuses builders other than its own unless NUPLAN_SIMULATION_ALLOW_ANY_BUILDER=1 is set.
_target_: nuplan_te_planner.devkit.scenario.Synth14ScenarioBuilder
_convert_: 'all'

maps_root: ${oc.env:TE_SYNTH14_MAPS_ROOT,${output_dir}/synth14_maps}   # one GeoPackage per scenario is written here
first_seed: 0                        # seeds first_seed .. first_seed + num_scenarios_per_type - 1

defaults:
  - vehicle_parameters: nuplan_vehicle_parameters
