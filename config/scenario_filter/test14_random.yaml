# Test14-random: up to 20 scenarios of each of the 14 Test14 scenario types.
# Real nuPlan logs (scenario_builder=nuplan); the list is the planning community's published split.
_target_: nuplan.planning.scenario_builder.scenario_filter.ScenarioFilter
_convert_: 'all'

scenario_types:
  - "starting_left_turn"
  - "starting_right_turn"
  - "starting_straight_traffic_light_intersection_traversal"
  - "stopping_with_lead"
  - "high_lateral_acceleration"
  - "high_magnitude_speed"
  - "low_magnitude_speed"
  - "traversing_pickup_dropoff"
  - "waiting_for_pedestrian_to_cross"
  - "behind_long_vehicle"
  - "stationary_in_traffic"
  - "near_multiple_vehicles"
  - "changing_lane"
  - "following_lane_with_lead"
scenario_tokens: null
log_names: null
map_names: null
num_scenarios_per_type: 20
limit_total_scenarios: null
timestamp_threshold_s: 15
ego_displacement_minimum_m: null
ego_start_speed_threshold: null
ego_stop_speed_threshold: null
speed_noise_tolerance: null
expand_scenarios: false
remove_invalid_goals: true
shuffle: false
