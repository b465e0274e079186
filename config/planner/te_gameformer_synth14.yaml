# TE planner preset: Synth14 with the shipped checkpoint (thresholds calibrated for it: 55% of the active neighbours frozen before each level; forecasts hedged by constant velocity; the plan head and the centre lines as candidates, PDM-Hybrid's output; each measured best with this checkpoint: checkpoints/MODEL_CARD.md).
# thresholds = [T^0, T^1]: before game level k an agent whose Trajectory Entropy at level k-1 is below T^(k-1) is frozen.
# Any field can be overridden on the command line, e.g. planner.te_gameformer_synth14.thresholds=[35,30].
te_gameformer_synth14:
  _target_: nuplan_te_planner.devkit.planner.TEGameFormerPlanner
  _convert_: 'all'
  # A GameFormer-Planner state dict. Unset: the shipped Synth14 checkpoint (not a nuPlan model; logged); random: random weights.
  checkpoint_path: ${oc.env:TE_GAMEFORMER_CHECKPOINT,null}
  thresholds: [2959.606, 47484.2891]
  freeze_ego: false                   # keep decoding the ego (its modes condition the plan head; see README)
  entropy_normalization: step         # step (paper, eq. 10) | displacement | final (section 4.4.2 ablation)
  candidate_sources: [planner_plan, centerline]   # + ego_modes: the paper's candidates (this checkpoint's lose junction turns)
  forecast_mode: hedged               # the worst of the model's most likely mode and constant velocity (best with this checkpoint) | most_likely | weighted | constant_velocity
  crossing_hypotheses: true           # hedged forecasts: a pedestrian waiting at a crosswalk on the route, facing it, may step out (false: no such hypothesis)
  pulling_away_hypotheses: true       # hedged forecasts: a vehicle or cyclist that is accelerating may keep accelerating (false: no such hypothesis)
  junction_entry_hypotheses: true     # with those: a vehicle standing at a junction entry across the route may pull away (false: only accelerating ones)
  hybrid_horizon_s: 2.0               # PDM-Hybrid's output: the winner to 2 s, then the planner head's plan (null: the winner)
  device: cpu                         # or cuda
  torch_threads: null                 # intra-op threads; null keeps torch's default
  precision: auto                     # the forward's arithmetic: auto (bfloat16 autocast where the CPU / GPU computes it natively, AVX512-BF16 or AMX: ~0.6x the forward, the shipped checkpoint's scores unchanged; float32 elsewhere) | "32" (float32) | bf16
  query_radius_m: 60.0                # lanes and crosswalks (GameFormer-Planner's map query)
  drivable_radius_m: 110.0            # drivable area and stop lines for the scorer
  repair_route: true                  # PDM-Closed's route repair at the first step (false: the route as given)
  progress_on_route_only: false       # true: a candidate's progress counts until it leaves the route's lanes (nuPlan's rule)
  lane_changes: false                 # true: centre-line proposals that change into a route lane beside the ego's (PDM-Closed's grid stays within 1 m of its lane)
  float32_states: true                # states rounded to float32, as the leaderboard's protobuf carries them (same trajectory in-process and remote)
  step_process: auto                  # auto: the step in a process of its own under thread-pool workers (GIL); always | never
  seed: 0                             # torch seed of the random weights (checkpoint_path: random)
  planner_name: te_gameformer_synth14
