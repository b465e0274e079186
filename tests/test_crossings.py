"""The hypothesis that a pedestrian waiting at a crosswalk on the route steps out (Synth14's zebra crossing)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from nuplan_te_planner.scenarios.families import generate
from nuplan_te_planner.scene import AgentType, Scene
from nuplan_te_planner.scoring import ScoringMap, constant_velocity_forecasts
from nuplan_te_planner.scoring.crossings import (
    CrossingConfig,
    crossing_pedestrians,
    stopping_distance_m,
    with_crossing_hypotheses,
)

DT = 0.1
STEPS = 40


@pytest.fixture(scope="module")
def scenario():
    # seed 37 of the tuning seeds: one pedestrian stands at the kerb, facing the road, until 1.5 s after the start
    return generate("waiting_for_pedestrian_to_cross", 37)


@pytest.fixture(scope="module")
def start(scenario):
    scene = scenario.scene(scenario.start_step)
    return scene, ScoringMap(scene)


def worst_case(scene: Scene):
    """The scene's constant-velocity forecasts, taken worst case as the hedged ones are."""
    return replace(constant_velocity_forecasts(scene, STEPS, DT), worst_case=True)


def with_ego_speed(scene: Scene, speed_mps) -> Scene:
    velocity = scene.ego.velocity_body.copy()
    velocity[:, 0] = speed_mps
    return replace(scene, ego=replace(scene.ego, velocity_body=velocity))


def test_a_pedestrian_waiting_at_the_kerb_is_thought_to_step_out_across_the_route(start):
    scene, scoring_map = start
    forecasts = worst_case(scene)
    pedestrian = np.flatnonzero(forecasts.agent_type == AgentType.PEDESTRIAN)
    assert len(pedestrian) == 1 and forecasts.speed_mps[pedestrian[0], 0, 0] < 0.1  # standing now
    hypotheses = with_crossing_hypotheses(scene, forecasts, scoring_map.route_path, DT)
    assert hypotheses.pose.shape[1] == forecasts.pose.shape[1] + 1
    walk = hypotheses.pose[pedestrian[0], -1]
    path = scoring_map.route_path
    _, lateral = path.project(walk[:, :2])
    assert abs(lateral[0]) > 1.4
    assert abs(lateral[10]) == pytest.approx(abs(lateral[0]) - 1.4, abs=0.05)  # 1 s on: 1.4 m closer to the path
    np.testing.assert_allclose(np.linalg.norm(np.diff(walk[:, :2], axis=0), axis=1) / DT, 1.4, rtol=1e-6)
    others = np.setdiff1d(np.arange(len(forecasts)), pedestrian)
    np.testing.assert_array_equal(hypotheses.pose[others, -1], forecasts.pose[others, 0])  # a repeat, no new risk
    assert hypotheses.worst_case and np.allclose(hypotheses.probability.sum(axis=1), 1.0)


def test_no_hypothesis_for_a_pedestrian_facing_away_from_the_road(start):
    """One who has just crossed stands at the far kerb facing away: it is not sent back."""
    scene, scoring_map = start
    forecasts = worst_case(scene)
    turned = forecasts.pose.copy()
    turned[..., 2] += np.pi
    away = replace(forecasts, pose=turned)
    assert crossing_pedestrians(scene, forecasts, scoring_map.route_path).any()
    assert not crossing_pedestrians(scene, away, scoring_map.route_path).any()
    assert with_crossing_hypotheses(scene, away, scoring_map.route_path, DT) is away


def test_no_hypothesis_once_the_ego_has_waited_or_can_no_longer_stop(start):
    scene, scoring_map = start
    forecasts = worst_case(scene)
    waited = with_ego_speed(scene, 0.0)  # stood still through its history
    assert not crossing_pedestrians(waited, forecasts, scoring_map.route_path).any()
    path = scoring_map.route_path
    s_ego = path.project(scene.ego.current_pose[None, :2])[0][0]
    s_ped = path.project(forecasts.pose[forecasts.agent_type == AgentType.PEDESTRIAN, 0, 0, :2])[0][0]
    gap_m = s_ped - s_ego
    config = CrossingConfig()
    fast = 1.0
    while stopping_distance_m(fast, config.comfortable_deceleration_mps2, config.time_to_collision_s) < gap_m:
        fast += 0.5
    assert not crossing_pedestrians(with_ego_speed(scene, fast), forecasts, path).any()  # too close to stop
    assert crossing_pedestrians(with_ego_speed(scene, 5.0), forecasts, path).any()


def test_probabilistic_forecasts_get_no_hypothesis(start):
    scene, scoring_map = start
    forecasts = constant_velocity_forecasts(scene, STEPS, DT)
    assert not forecasts.worst_case
    assert with_crossing_hypotheses(scene, forecasts, scoring_map.route_path, DT) is forecasts


def test_stopping_distance_keeps_the_time_to_collision_bound():
    # slow enough to cover the rest within the bound at once: the bound's projection alone
    assert stopping_distance_m(3.0, 2.5, 1.5) == pytest.approx(4.5)
    # 10 m/s braking at 2.5 m/s^2 down to 3.75 m/s, then 1.5 s of projection at that speed
    assert stopping_distance_m(10.0, 2.5, 1.5) == pytest.approx((100 - 3.75**2) / 5 + 3.75 * 1.5)
    assert stopping_distance_m(10.0, 2.5, 0.0) == pytest.approx(20.0)
    assert stopping_distance_m(-1.0, 2.5, 1.5) == 0.0
