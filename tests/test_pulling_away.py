"""The hypothesis that a vehicle pulling away keeps accelerating (Synth14's cross traffic leaving its stop line)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from nuplan_te_planner.planner import SHIPPED_CHECKPOINT_OPTIONS, PlannerConfig
from nuplan_te_planner.scenarios.families import generate
from nuplan_te_planner.scoring import constant_velocity_forecasts
from nuplan_te_planner.scoring.pulling_away import (
    PullingAwayConfig,
    observed_acceleration_mps2,
    with_pulling_away_hypotheses,
)

DT = 0.1
STEPS = 40
#: Tuning seed 33 of starting_left_turn: agent 0 drives on at 9.8 m/s (oncoming), agent 1 (cross traffic) stops at
#: its line at 4.5 s and pulls away from 5.0 s, at about 1.5 m/s^2.
SEED = 33
PULLING_STEP_S = 5.5


@pytest.fixture(scope="module")
def scenario():
    return generate("starting_left_turn", SEED)


@pytest.fixture(scope="module")
def pulling_scene(scenario):
    return scenario.scene(scenario.start_step + int(round(PULLING_STEP_S / DT)))


def worst_case(scene):
    return replace(constant_velocity_forecasts(scene, STEPS, DT), worst_case=True)


def test_the_car_leaving_its_stop_line_is_thought_to_keep_accelerating_and_the_steady_one_is_not(pulling_scene):
    forecasts = worst_case(pulling_scene)
    acceleration = observed_acceleration_mps2(pulling_scene, forecasts.track_tokens, 0.5)
    oncoming, cross = forecasts.track_tokens.index(f"starting_left_turn_{SEED}_agent_0"), forecasts.track_tokens.index(
        f"starting_left_turn_{SEED}_agent_1"
    )
    assert acceleration[cross] > 1.0 and abs(acceleration[oncoming]) < 0.2
    hypotheses = with_pulling_away_hypotheses(pulling_scene, forecasts, DT)
    assert hypotheses.pose.shape[1] == forecasts.pose.shape[1] + 1 and hypotheses.worst_case
    # the cross car: straight on along its heading, its speed rising at the observed rate from its current one
    mode = hypotheses.pose[cross, -1]
    speed = hypotheses.speed_mps[cross, -1]
    assert speed[0] == pytest.approx(forecasts.speed_mps[cross, 0, 0])
    np.testing.assert_allclose(np.diff(speed[1:]) / DT, min(acceleration[cross], 2.5), rtol=1e-6)
    travelled = np.linalg.norm(mode[-1, :2] - mode[0, :2])
    constant = np.linalg.norm(forecasts.pose[cross, 0, -1, :2] - forecasts.pose[cross, 0, 0, :2])
    assert travelled > constant + 8.0  # 4 s at >= 1 m/s^2 more
    np.testing.assert_allclose(mode[:, 2], mode[0, 2])
    # every other agent repeats its mode in the new slot (no new hypothesis for it)
    np.testing.assert_array_equal(hypotheses.pose[oncoming, -1], forecasts.pose[oncoming, 0])
    assert hypotheses.probability[:, -1].tolist() == [0.0] * len(forecasts)


def test_no_hypothesis_without_an_acceleration_or_for_forecasts_that_are_not_worst_case(scenario, pulling_scene):
    steady = scenario.scene(scenario.start_step)  # the cross car is braking to its line: no one pulls away
    assert with_pulling_away_hypotheses(steady, worst_case(steady), DT).pose.shape[1] == 1
    plain = constant_velocity_forecasts(pulling_scene, STEPS, DT)
    assert with_pulling_away_hypotheses(pulling_scene, plain, DT) is plain
    stricter = PullingAwayConfig(min_acceleration_mps2=3.0)
    assert with_pulling_away_hypotheses(pulling_scene, worst_case(pulling_scene), DT, stricter).pose.shape[1] == 1
    with pytest.raises(ValueError):
        PullingAwayConfig(max_speed_mps=0.0)


def test_the_left_turn_waits_for_the_car_that_pulls_away_in_closed_loop(scenario):
    """Without the hypothesis the ego took the gap behind the oncoming car at 5.5 s as the cross car left its line,
    found every candidate colliding at 6.0 s, stopped in its path and was hit (NR-CLS 0); with it, it waits."""
    from nuplan_te_planner.runner import metrics
    from nuplan_te_planner.runner.planners import TEPlannerAdapter
    from nuplan_te_planner.runner.simulation import run

    planner = TEPlannerAdapter.build(None, PlannerConfig(**SHIPPED_CHECKPOINT_OPTIONS))
    result = metrics.evaluate(run(scenario, planner, "closed_loop_nonreactive_agents"))
    assert result.metrics["no_ego_at_fault_collisions"] == 1.0
    assert result.metrics["time_to_collision_within_bound"] == 1.0
