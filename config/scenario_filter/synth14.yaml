# All 14 Synth14 types (named after nuPlan's Test14 types), one scenario (seed) per type.
# Synth14ScenarioBuilder honours scenario_types, num_scenarios_per_type, scenario_tokens ("<type>_<seed>") and
# limit_total_scenarios; the remaining fields concern real logs and are ignored.
_target_: nuplan.planning.scenario_builder.scenario_filter.ScenarioFilter
_convert_: 'all'

scenario_types:
  - behind_long_vehicle
  - changing_lane
  - following_lane_with_lead
  - high_lateral_acceleration
  - high_magnitude_speed
  - low_magnitude_speed
  - near_multiple_vehicles
  - starting_left_turn
  - starting_right_turn
  - starting_straight_traffic_light_intersection_traversal
  - stationary_in_traffic
  - stopping_with_lead
  - traversing_pickup_dropoff
  - waiting_for_pedestrian_to_cross
scenario_tokens: null
log_names: null
map_names: null
num_scenarios_per_type: 1
limit_total_scenarios: null
timestamp_threshold_s: null
ego_displacement_minimum_m: null
ego_start_speed_threshold: null
ego_stop_speed_threshold: null
speed_noise_tolerance: null
expand_scenarios: false
remove_invalid_goals: false
shuffle: false
