# TE planner preset: Test14-hard, OLS and NR-CLS.
# thresholds = [T^0, T^1]: before game level k an agent whose Trajectory Entropy at level k-1 is below T^(k-1) is frozen.
# Any field can be overridden on the command line, e.g. planner.te_gameformer_test14_hard.thresholds=[35,30].
te_gameformer_test14_hard:
  _target_: nuplan_te_planner.devkit.planner.TEGameFormerPlanner
  _convert_: 'all'
  # A GameFormer-Planner state dict. Unset: the shipped Synth14 checkpoint (not a nuPlan model; logged); random: random weights.
  checkpoint_path: ${oc.env:TE_GAMEFORMER_CHECKPOINT,null}
  thresholds: [30.0, 25.0]
  freeze_ego: false                   # the ego's modes are the candidates: keep decoding it (see README)
  entropy_normalization: step         # step (paper, eq. 10) | displacement | final (section 4.4.2 ablation)
  candidate_sources: [ego_modes, planner_plan, centerline]
  forecast_mode: most_likely          # most_likely | weighted | constant_velocity | hedged
  crossing_hypotheses: true           # hedged forecasts: a pedestrian waiting at a crosswalk on the route, facing it, may step out (false: no such hypothesis)
  pulling_away_hypotheses: true       # hedged forecasts: a vehicle or cyclist that is accelerating may keep accelerating (false: no such hypothesis)
  junction_entry_hypotheses: true     # with those: a vehicle standing at a junction entry across the route may pull away (false: only accelerating ones)
  hybrid_horizon_s: null              # e.g. 2.0: PDM-Hybrid's output, winner to 2 s then the learned plan
  device: cpu                         # or cuda
  torch_threads: null                 # intra-op threads; null keeps torch's default
  precision: "32"                     # the forward's arithmetic: "32" (float32) | bf16 (bfloat16 autocast: ~0.6x the forward on CPUs with AVX512-BF16 / AMX, cm from float32) | auto (bf16 where native)
  query_radius_m: 60.0                # lanes and crosswalks (GameFormer-Planner's map query)
  drivable_radius_m: 110.0            # drivable area and stop lines for the scorer
  repair_route: true                  # PDM-Closed's route repair at the first step (false: the route as given)
  progress_on_route_only: false       # true: a candidate's progress counts until it leaves the route's lanes (nuPlan's rule)
  lane_changes: false                 # true: centre-line proposals that change into a route lane beside the ego's (PDM-Closed's grid stays within 1 m of its lane)
  float32_states: true                # states rounded to float32, as the leaderboard's protobuf carries them (same trajectory in-process and remote)
  step_process: auto                  # auto: the step in a process of its own under thread-pool workers (GIL); always | never
  seed: 0                             # torch seed of the random weights (checkpoint_path: random)
  planner_name: te_gameformer_test14_hard
