"""nuPlan's metrics over a whole run, the scenario scores, and nuPlan's aggregation.

Closed loop: the run's ego states are one "candidate" of the scorer (:class:`~nuplan_te_planner.scoring.
CandidateScorer`, the same metric code that chooses the planner's trajectories), over the whole 15 s, against the
agents' real states, with ``ego_progress`` normalised by the expert's progress along the route (nuPlan's
``ego_progress_along_expert_route``). Open loop: nuPlan's ``planner_expert_*_within_bound`` and miss rate at the 3, 5
and 8 s horizons, sampled at 1 Hz.

Aggregation follows ``WeightedAverageMetricAggregator``: a scenario's score is the product of the multiplier metrics
times the weighted average of the others; a scenario type's score is the mean of its scenarios'; the final score is
the mean over all scenarios (types weighted by their scenario counts).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from nuplan_te_planner.control import PACIFICA
from nuplan_te_planner.runner.simulation import RunHistory
from nuplan_te_planner.scene import AgentsHistory, Scene
from nuplan_te_planner.scoring import (
    MULTIPLICATIVE_METRICS,
    WEIGHTED_METRICS,
    AgentForecasts,
    CandidateScorer,
    MapConfig,
    ScorerConfig,
    ScoringMap,
)

OPEN_LOOP_METRICS = (
    "planner_expert_average_l2_error_within_bound",
    "planner_expert_final_l2_error_within_bound",
    "planner_expert_average_heading_error_within_bound",
    "planner_expert_final_heading_error_within_bound",
    "planner_miss_rate_within_bound",
)
OPEN_LOOP_WEIGHTS = {
    "planner_expert_average_l2_error_within_bound": 1.0,
    "planner_expert_final_l2_error_within_bound": 1.0,
    "planner_expert_average_heading_error_within_bound": 2.0,
    "planner_expert_final_heading_error_within_bound": 2.0,
}
# nuPlan's closed-loop metric names (the scorer's "ego_progress" is nuPlan's "ego_progress_along_expert_route")
CLOSED_LOOP_NAMES = {name: name for name in MULTIPLICATIVE_METRICS + WEIGHTED_METRICS}
CLOSED_LOOP_NAMES["ego_progress"] = "ego_progress_along_expert_route"


@dataclass(frozen=True)
class OpenLoopConfig:
    """nuPlan's open-loop thresholds."""

    horizons_s: Tuple[int, ...] = (3, 5, 8)
    max_average_l2_error_m: float = 8.0
    max_final_l2_error_m: float = 8.0
    max_average_heading_error_rad: float = 0.8
    max_final_heading_error_rad: float = 0.8
    max_displacement_m: Tuple[float, ...] = (6.0, 8.0, 16.0)
    max_miss_rate: float = 0.3


@dataclass
class ScenarioResult:
    """One scenario's metric scores (nuPlan's names) and its score."""

    token: str
    scenario_type: str
    challenge: str
    planner: str
    metrics: Dict[str, float]
    score: float
    runtime_s: List[float] = field(default_factory=list)
    planner_failures: int = 0


def scenario_score(metrics: Dict[str, float], multipliers: Sequence[str], weights: Dict[str, float]) -> float:
    """nuPlan's per-scenario score: product of the multipliers times the weighted average of the rest (``None``
    metrics are skipped, as nuPlan does)."""
    factor = 1.0
    total, weight_sum = 0.0, 0.0
    for name, value in metrics.items():
        if value is None:
            continue
        if name in multipliers:
            factor *= value
        else:
            w = weights.get(name, 1.0)
            total += w * value
            weight_sum += w
    return factor * (total / weight_sum if weight_sum else 0.0)


def closed_loop_metrics(history: RunHistory, scorer_config: Optional[ScorerConfig] = None) -> Dict[str, float]:
    """nuPlan's closed-loop metrics of a run (nuPlan has no red-light metric, so red lights are not obstacles here)."""
    scorer_config = scorer_config or ScorerConfig(red_lights_are_obstacles=False)
    scenario = history.scenario
    s = scenario.start_step
    # the map as the scorer sees it: every element, route flags and light states at the start
    context = scenario.map.context(
        scenario.ego.pose[s, :2], 1e6, scenario.route_roadblock_ids, scenario.light_states(s)
    )
    scene = Scene(scenario.expert_history(s), scenario.agents_window(s), context, scenario.route_roadblock_ids)
    scoring_map = ScoringMap(scene, MapConfig(path_length_m=1000.0))
    agents: AgentsHistory = scenario.agents
    agent_pose, agent_speed = _absent_far_away(history.agent_pose, history.agent_speed, agents.observed[s:])
    forecasts = AgentForecasts(
        agents.track_tokens,
        agents.agent_type,
        agents.size[s],
        agent_pose.transpose(1, 0, 2)[:, None],
        agent_speed.T[:, None],
        np.ones((len(agents), 1)),
        np.zeros(len(agents), dtype=bool),
    )
    scorer = CandidateScorer(scorer_config, PACIFICA)
    expert = scenario.ego.pose[None, s : scenario.end_step + 1]
    expert_progress = float(scorer.progress_m(expert, scoring_map)[0])
    scores = scorer.score(history.ego, forecasts, scoring_map, reference_progress_m=expert_progress)
    return {
        CLOSED_LOOP_NAMES[name]: float(scores.metrics[name][0]) for name in MULTIPLICATIVE_METRICS + WEIGHTED_METRICS
    }


#: where an agent that is not in the scene at a step (a recorded track before it appears or after it is lost)
#: is put for the metrics: far from everything, so that it neither collides nor counts for time to collision [m]
ABSENT_AGENT_XY_M = (1.0e7, 1.0e7)


def _absent_far_away(pose: np.ndarray, speed: np.ndarray, observed: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """``pose`` ``(N + 1, A, 3)`` and ``speed`` ``(N + 1, A)`` with unobserved entries moved away (unchanged when
    every agent is observed throughout, as in Synth14)."""
    observed = observed[: len(pose)]
    if observed.all():
        return pose, speed
    pose, speed = pose.copy(), speed.copy()
    absent = ~observed
    pose[absent, 0] = ABSENT_AGENT_XY_M[0] + 100.0 * np.nonzero(absent)[1]
    pose[absent, 1] = ABSENT_AGENT_XY_M[1]
    speed[absent] = 0.0
    return pose, speed


def open_loop_metrics(history: RunHistory, config: OpenLoopConfig = OpenLoopConfig()) -> Dict[str, float]:
    scenario = history.scenario
    horizon = max(config.horizons_s)
    errors, heading_errors = [], []
    for step, trajectory in history.planned:
        t = trajectory.time_s[0] + np.arange(1, horizon + 1)  # 1 Hz
        heading = np.unwrap(trajectory.pose[:, 2])
        planned = np.stack(
            [
                np.interp(t, trajectory.time_s, trajectory.pose[:, 0]),
                np.interp(t, trajectory.time_s, trajectory.pose[:, 1]),
                np.interp(t, trajectory.time_s, heading),
            ],
            -1,
        )
        wanted = step + 10 * np.arange(1, horizon + 1)
        index = np.minimum(wanted, len(scenario.ego.pose) - 1)
        expert = scenario.ego.pose[index]
        p, x = PACIFICA.center_pose(planned), PACIFICA.center_pose(expert)
        error = np.hypot(p[:, 0] - x[:, 0], p[:, 1] - x[:, 1])
        heading_error = np.abs(np.angle(np.exp(1j * (p[:, 2] - x[:, 2]))))
        logged = wanted < len(scenario.ego.pose)
        if not logged.all():  # a recorded log ends sooner: the missing seconds repeat the last compared one
            last = max(int(np.flatnonzero(logged)[-1]) if logged.any() else 0, 0)
            error[~logged] = error[last] if logged.any() else error[0]
            heading_error[~logged] = heading_error[last] if logged.any() else heading_error[0]
        errors.append(error)
        heading_errors.append(heading_error)
    errors, heading_errors = np.array(errors), np.array(heading_errors)  # (frames, horizon)
    ade = np.array([errors[:, :h].mean(axis=1) for h in config.horizons_s])  # (horizons, frames)
    fde = np.array([errors[:, h - 1] for h in config.horizons_s])
    mde = np.array([errors[:, :h].max(axis=1) for h in config.horizons_s])
    ahe = np.array([heading_errors[:, :h].mean(axis=1) for h in config.horizons_s])
    fhe = np.array([heading_errors[:, h - 1] for h in config.horizons_s])
    miss = np.array([(mde[i] > config.max_displacement_m[i]).mean() for i in range(len(config.horizons_s))])
    return {
        "planner_expert_average_l2_error_within_bound": max(0.0, 1 - ade.mean() / config.max_average_l2_error_m),
        "planner_expert_final_l2_error_within_bound": max(0.0, 1 - fde.mean() / config.max_final_l2_error_m),
        "planner_expert_average_heading_error_within_bound": max(
            0.0, 1 - ahe.mean() / config.max_average_heading_error_rad
        ),
        "planner_expert_final_heading_error_within_bound": max(
            0.0, 1 - fhe.mean() / config.max_final_heading_error_rad
        ),
        "planner_miss_rate_within_bound": float(np.all(miss <= config.max_miss_rate)),
    }


def evaluate(history: RunHistory) -> ScenarioResult:
    """The run's metrics and score with nuPlan's weights for its challenge."""
    if history.challenge == "open_loop_boxes":
        metrics = open_loop_metrics(history)
        score = scenario_score(metrics, ("planner_miss_rate_within_bound",), OPEN_LOOP_WEIGHTS)
    else:
        metrics = closed_loop_metrics(history)
        weights = {CLOSED_LOOP_NAMES[name]: w for name, w in ScorerConfig().weights}
        score = scenario_score(metrics, tuple(CLOSED_LOOP_NAMES[m] for m in MULTIPLICATIVE_METRICS), weights)
    return ScenarioResult(
        history.scenario.token,
        history.scenario.scenario_type,
        history.challenge,
        history.planner,
        metrics,
        score,
        list(history.runtime_s),
        history.planner_failures,
    )


def aggregate(results: Sequence[ScenarioResult]) -> Dict[str, Tuple[float, int]]:
    """nuPlan's aggregation: ``{scenario_type: (mean score, count)}`` plus ``"final_score"`` over all scenarios."""
    by_type: Dict[str, List[float]] = {}
    for result in results:
        by_type.setdefault(result.scenario_type, []).append(result.score)
    out = {name: (float(np.mean(scores)), len(scores)) for name, scores in sorted(by_type.items())}
    total = sum(n for _, n in out.values())
    out["final_score"] = (sum(mean * n for mean, n in out.values()) / total if total else float("nan"), total)
    return out
