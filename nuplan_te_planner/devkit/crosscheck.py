"""Score nuPlan's own simulation logs with the devkit-free runner's metrics, next to nuPlan's scores.

For a ``run_simulation`` output folder over Synth14 (``scenario_builder=synth14``, simulation log callback on, the
default), each scenario's log (the ego states nuPlan's controller produced, the agents it observed, the planner's
trajectories) becomes a :class:`~nuplan_te_planner.runner.simulation.RunHistory` and is scored by
:func:`~nuplan_te_planner.runner.metrics.evaluate`. Equal numbers mean the devkit-free runner's metrics and
aggregation are nuPlan's on the same driving; ``te-planner crosscheck`` prints the table.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np

from nuplan_te_planner.devkit import require_devkit

require_devkit()

import pandas as pd  # noqa: E402
from nuplan.planning.simulation.simulation_log import SimulationLog  # noqa: E402

from nuplan_te_planner.control import Rollout  # noqa: E402
from nuplan_te_planner.planner import PlannedTrajectory  # noqa: E402
from nuplan_te_planner.runner.metrics import evaluate  # noqa: E402
from nuplan_te_planner.runner.simulation import CHALLENGES, OPEN_LOOP_SAMPLE_STEPS, RunHistory  # noqa: E402

#: Where a parked (unobserved) agent is put: far from everything, so that it touches nothing.
_PARKED = (1.0e6, 1.0e6, 0.0)


@dataclass
class CrosscheckRow:
    """One scenario: our score and nuPlan's (x1, in [0, 1]) and every metric on which they differ by more than 0.01."""

    challenge: str
    planner: str
    scenario: str
    ours: float
    nuplan: float
    differing: Dict[str, str] = field(default_factory=dict)


def run_history_from_log(log: SimulationLog, challenge: str) -> RunHistory:
    """A nuPlan simulation log of a Synth14 scenario as the runner's :class:`RunHistory`.

    nuPlan simulates iterations ``0 .. n-2`` of an ``n``-iteration scenario and compares with the expert's ``n``
    states; the runner's scenario is cut to the same ``n - 1`` steps so that its expert reference is the same.
    """
    scenario = replace(log.scenario.synth14, duration_steps=log.scenario.get_number_of_iterations() - 1)
    samples = log.simulation_history.data
    egos = [sample.ego_state for sample in samples]
    time_s = np.array([e.time_point.time_s for e in egos])
    ego = Rollout(
        time_s - time_s[0],
        np.array([[[e.rear_axle.x, e.rear_axle.y, e.rear_axle.heading] for e in egos]]),
        np.array([[e.dynamic_car_state.rear_axle_velocity_2d.x for e in egos]]),
        np.array([[e.dynamic_car_state.rear_axle_acceleration_2d.x for e in egos]]),
        np.array([[e.tire_steering_angle for e in egos]]),
        np.array([[e.dynamic_car_state.angular_velocity for e in egos]]),
        np.array([[e.dynamic_car_state.angular_acceleration for e in egos]]),
    )
    column = {token: k for k, token in enumerate(scenario.agents.track_tokens)}
    agent_pose = np.tile(np.array(_PARKED), (len(samples), len(column), 1))
    agent_speed = np.zeros((len(samples), len(column)))
    for i, sample in enumerate(samples):
        objects = [o for o in sample.observation.tracked_objects.tracked_objects if o.track_token in column]
        if not objects:
            continue
        k = np.array([column[o.track_token] for o in objects])
        agent_pose[i, k] = [[o.center.x, o.center.y, o.center.heading] for o in objects]
        agent_speed[i, k] = [float(np.hypot(*o.velocity.array)) if hasattr(o, "velocity") else 0.0 for o in objects]
    planned = []
    if challenge == "open_loop_boxes":
        for i in range(0, len(samples), OPEN_LOOP_SAMPLE_STEPS):
            states = samples[i].trajectory.get_sampled_trajectory()
            planned.append(
                (
                    scenario.start_step + i,
                    PlannedTrajectory(
                        np.array([s.time_point.time_s for s in states]),
                        np.array([[s.rear_axle.x, s.rear_axle.y, s.rear_axle.heading] for s in states]),
                        np.array([s.dynamic_car_state.rear_axle_velocity_2d.x for s in states]),
                        np.array([s.dynamic_car_state.rear_axle_acceleration_2d.x for s in states]),
                        np.array([s.dynamic_car_state.angular_velocity for s in states]),
                    ),
                )
            )
    return RunHistory(scenario, challenge, log.planner.name(), ego, agent_pose, agent_speed, planned)


def _challenge_and_scores(output_dir: Path) -> tuple:
    files = sorted((output_dir / "aggregator_metric").glob("*.parquet"))
    if not files:
        raise FileNotFoundError(f"no nuPlan aggregator scores under {output_dir}/aggregator_metric")
    challenge = next((c for c in CHALLENGES if files[0].name.startswith(c)), None)
    if challenge is None:
        raise ValueError(f"{files[0].name} names none of the challenges {CHALLENGES}")
    return challenge, pd.read_parquet(files[0])


def crosscheck(output_dir: str, planner: Optional[str] = None) -> List[CrosscheckRow]:
    """Rows for every Synth14 scenario log under ``output_dir`` (optionally one planner's)."""
    root = Path(output_dir)
    challenge, table = _challenge_and_scores(root)
    logs = sorted((root / "simulation_log").rglob("*.msgpack.xz"))
    if not logs:
        raise FileNotFoundError(f"no simulation logs under {root}/simulation_log (is the log callback on?)")
    rows = []
    for path in logs:
        log = SimulationLog.load_data(path)
        if planner is not None and log.planner.name() != planner:
            continue
        if not hasattr(log.scenario, "synth14"):
            raise ValueError(f"{path} is not a Synth14 scenario: only Synth14 runs can be cross-checked")
        result = evaluate(run_history_from_log(log, challenge))
        theirs = table[(table["scenario"] == log.scenario.token) & (table["planner_name"] == log.planner.name())]
        if theirs.empty:
            raise ValueError(f"nuPlan's aggregator has no score for {log.scenario.token} / {log.planner.name()}")
        theirs = theirs.iloc[0]
        differing = {
            name: f"{value:.3f} vs {float(theirs[name]):.3f}"
            for name, value in result.metrics.items()
            if name in theirs and theirs[name] is not None and abs(value - float(theirs[name])) > 0.01
        }
        rows.append(
            CrosscheckRow(
                challenge, log.planner.name(), log.scenario.token, result.score, float(theirs["score"]), differing
            )
        )
    return rows
