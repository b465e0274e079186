# Every scenario of the recorded logs under scenario_builder.data_root.
# RealLogScenarioBuilder honours scenario_types (sources: nuscenes, waymo, ngsim, ...), log_names
# ("<source>__<file stem>"), scenario_tokens ("<source>__<file stem>__<ego track>__<start step>") and
# limit_total_scenarios; the remaining fields concern nuPlan's database and are ignored.
_target_: nuplan.planning.scenario_builder.scenario_filter.ScenarioFilter
_convert_: 'all'

scenario_types: null
scenario_tokens: null
log_names: null
map_names: null
num_scenarios_per_type: null
limit_total_scenarios: null
timestamp_threshold_s: null
ego_displacement_minimum_m: null
ego_start_speed_threshold: null
ego_stop_speed_threshold: null
speed_noise_tolerance: null
expand_scenarios: false
remove_invalid_goals: false
shuffle: false
