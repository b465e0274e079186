"""The hypothesis that a vehicle pulling away keeps accelerating (Synth14's cross traffic leaving its stop line)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from nuplan_te_planner.planner import SHIPPED_CHECKPOINT_OPTIONS, PlannerConfig
from nuplan_te_planner.scenarios.families import generate
from nuplan_te_planner.scene import TrafficLightStatus
from nuplan_te_planner.scoring import MapConfig, ScoringMap, constant_velocity_forecasts
from nuplan_te_planner.scoring.pulling_away import (
    JunctionEntryConfig,
    PullingAwayConfig,
    observed_acceleration_mps2,
    standing_at_junction_entries,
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


#: Tuning seed 34 of starting_left_turn: agent 2 (cross traffic from the west) stops at its line at 6.0 s, stands
#: while the oncoming agent 0 passes and pulls away at 7.0 s, at 1.5 m/s^2 - the moment the gap opens for the ego.
STANDING_SEED = 34
STANDING_STEP_S = 6.0


@pytest.fixture(scope="module")
def standing_scenario():
    return generate("starting_left_turn", STANDING_SEED)


def crawling(scene, speed_mps):
    """``scene`` with the ego's history at a constant ``speed_mps`` (the logged expert stands at its line)."""
    velocity = np.tile([speed_mps, 0.0], (len(scene.ego.time_s), 1))
    return replace(scene, ego=replace(scene.ego, velocity_body=velocity))


def test_the_car_standing_at_its_line_across_the_turn_is_thought_to_pull_away(standing_scenario):
    scene = crawling(standing_scenario.scene(standing_scenario.start_step + int(round(STANDING_STEP_S / DT))), 0.4)
    forecasts = worst_case(scene)
    scoring_map = ScoringMap(scene, MapConfig())
    cross = forecasts.track_tokens.index(f"starting_left_turn_{STANDING_SEED}_agent_2")
    assert forecasts.speed_mps[cross, 0, 0] < 0.1  # it stands: the measured acceleration gives it nothing
    expected = np.zeros(len(forecasts), dtype=bool)
    expected[cross] = True  # the oncoming cars drive on at speed: no hypothesis for them
    np.testing.assert_array_equal(standing_at_junction_entries(scene, forecasts, scoring_map), expected)
    hypotheses = with_pulling_away_hypotheses(scene, forecasts, DT, PullingAwayConfig(), scoring_map)
    assert hypotheses.pose.shape[1] == 2
    np.testing.assert_allclose(np.diff(hypotheses.speed_mps[cross, -1, 1:]) / DT, 2.0, rtol=1e-6)
    # without the map (or with the rule off) only accelerating agents qualify
    assert with_pulling_away_hypotheses(scene, forecasts, DT).pose.shape[1] == 1
    off = PullingAwayConfig(junction_entry=None)
    assert with_pulling_away_hypotheses(scene, forecasts, DT, off, scoring_map).pose.shape[1] == 1


def test_no_standing_hypothesis_at_red_once_the_ego_has_waited_or_when_it_can_no_longer_stop(standing_scenario):
    scene = standing_scenario.scene(standing_scenario.start_step + int(round(STANDING_STEP_S / DT)))
    moving = crawling(scene, 0.4)
    forecasts = worst_case(moving)
    # the logged expert has stood at its line for 1.5 s: the standing car is taken to let it pass
    assert not standing_at_junction_entries(scene, worst_case(scene), ScoringMap(scene, MapConfig())).any()
    # red for every lane off the route: the cross car waits at its light
    lanes = moving.map.lanes
    lights = np.where(lanes.on_route, lanes.traffic_light, TrafficLightStatus.RED)
    at_red = replace(moving, map=replace(moving.map, lanes=replace(lanes, traffic_light=lights)))
    assert not standing_at_junction_entries(at_red, forecasts, ScoringMap(at_red, MapConfig())).any()
    # at 8 m/s the ego cannot stop short of the crossing 5 m ahead any more
    fast = crawling(scene, 8.0)
    assert not standing_at_junction_entries(fast, worst_case(fast), ScoringMap(fast, MapConfig())).any()
    # with a reach of 3 m its straight-on line ends before the route (8 m ahead of it)
    narrow = JunctionEntryConfig(reach_m=3.0)
    assert not standing_at_junction_entries(moving, forecasts, ScoringMap(moving, MapConfig()), narrow).any()
    with pytest.raises(ValueError):
        JunctionEntryConfig(min_crossing_angle_deg=90.0)


def test_the_left_turn_waits_for_the_car_standing_at_its_line_in_closed_loop(standing_scenario):
    """Without the standing rule the ego crept into the junction as the oncoming car passed, the cross car pulled
    away at the same moment and hit it (NR-CLS 0); with it, the ego waits for the cross car."""
    from nuplan_te_planner.runner import metrics
    from nuplan_te_planner.runner.planners import TEPlannerAdapter
    from nuplan_te_planner.runner.simulation import run

    planner = TEPlannerAdapter.build(None, PlannerConfig(**SHIPPED_CHECKPOINT_OPTIONS))
    result = metrics.evaluate(run(standing_scenario, planner, "closed_loop_nonreactive_agents"))
    assert result.metrics["no_ego_at_fault_collisions"] == 1.0
    assert result.metrics["time_to_collision_within_bound"] == 1.0
