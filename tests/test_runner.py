"""The devkit-free runner: challenges, nuPlan's run metrics and its aggregation."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from nuplan_te_planner.control import Rollout
from nuplan_te_planner.planner import PlannedTrajectory
from nuplan_te_planner.runner.metrics import (
    ScenarioResult,
    aggregate,
    closed_loop_metrics,
    evaluate,
    scenario_score,
)
from nuplan_te_planner.runner.planners import ExpertReplay, IDMFollower, RunnerPlanner
from nuplan_te_planner.runner.simulation import CHALLENGES, run
from nuplan_te_planner.scenarios import geometry
from nuplan_te_planner.scenarios.families import generate

DT = 0.1


class ConstantTurn(RunnerPlanner):
    """Keeps the current speed and drives an arc of constant yaw rate (0: straight ahead)."""

    name = "constant_turn"

    def __init__(self, yaw_rate: float = 0.0, speed: float = None) -> None:
        self.yaw_rate, self.speed = yaw_rate, speed

    def plan(self, scene, step):
        x, y, h = scene.ego.current_pose
        v = self.speed if self.speed is not None else float(scene.ego.velocity_body[-1, 0])
        t = np.arange(81) * DT
        heading = h + self.yaw_rate * t
        xy = np.stack(
            [
                x + np.cumsum(np.r_[0, v * np.cos(heading[:-1]) * DT]),
                y + np.cumsum(np.r_[0, v * np.sin(heading[:-1]) * DT]),
            ],
            -1,
        )
        return PlannedTrajectory.from_poses(scene.time_s + t, np.column_stack([xy, heading]), v)


class Raises(RunnerPlanner):
    name = "raises"

    def plan(self, scene, step):
        raise RuntimeError("planner bug")


def with_ego(history, path_xy, speed):
    """The run with the ego replaced by one driving ``path_xy`` at constant ``speed`` (rear axle)."""
    n = history.ego.pose.shape[1]
    s = np.arange(n) * DT * speed
    arc = geometry.arc_length(path_xy)
    x, y = np.interp(s, arc, path_xy[:, 0]), np.interp(s, arc, path_xy[:, 1])
    heading = np.unwrap(np.arctan2(np.gradient(y), np.gradient(x)))
    zeros = np.zeros((1, n))
    ego = Rollout(
        np.arange(n) * DT, np.stack([x, y, heading], -1)[None], np.full((1, n), speed), zeros, zeros, zeros, zeros
    )
    return dataclasses.replace(history, ego=ego)


@pytest.fixture(scope="module")
def following():
    scenario = generate("following_lane_with_lead", 0)
    return scenario, run(scenario, ExpertReplay(), "closed_loop_nonreactive_agents")


def test_expert_replay_scores_one_in_every_challenge(following):
    scenario, _ = following
    for challenge in CHALLENGES:
        result = evaluate(run(scenario, ExpertReplay(), challenge))
        assert result.score > 0.95, (challenge, result.metrics)
        assert result.planner_failures == 0


def test_open_loop_expert_has_no_error():
    scenario = generate("changing_lane", 1)
    result = evaluate(run(scenario, ExpertReplay(), "open_loop_boxes"))
    assert result.metrics["planner_expert_average_l2_error_within_bound"] == pytest.approx(1.0, abs=1e-6)
    assert result.metrics["planner_miss_rate_within_bound"] == 1.0
    assert result.score == pytest.approx(1.0, abs=1e-6)


def test_a_run_that_collides_scores_zero():
    scenario = generate("stopping_with_lead", 0)  # the lead stops; driving on at constant speed hits it
    result = evaluate(run(scenario, ConstantTurn(0.0), "closed_loop_nonreactive_agents"))
    assert result.metrics["no_ego_at_fault_collisions"] == 0.0
    assert result.score == 0.0


def test_a_run_that_leaves_the_road_scores_zero():
    scenario = generate("following_lane_with_lead", 2)
    result = evaluate(run(scenario, ConstantTurn(-0.15), "closed_loop_nonreactive_agents"))
    assert result.metrics["drivable_area_compliance"] == 0.0
    assert result.score == 0.0


def test_standing_still_is_not_making_progress(following):
    scenario, _ = following
    result = evaluate(run(scenario, ConstantTurn(0.0, speed=0.0), "closed_loop_nonreactive_agents"))
    assert result.metrics["ego_is_making_progress"] == 0.0
    assert result.metrics["ego_progress_along_expert_route"] < 0.2
    assert result.score == 0.0


def test_speeding_costs_nuplans_speed_limit_score(following):
    scenario, history = following
    limit = scenario.map.lanes.speed_limit_mps[0]
    path = scenario.map.path([i for i in scenario.map.lanes.ids if i.endswith("_l1")])  # the free lane
    far = dataclasses.replace(history, agent_pose=history.agent_pose + 1e4)
    metrics = closed_loop_metrics(with_ego(far, path, limit + 1.0))
    assert metrics["speed_limit_compliance"] == pytest.approx(1 - 151 * DT * 1.0 / (2.23 * 15.0), abs=1e-3)


def test_driving_against_traffic_costs_what_nuplan_charges():
    scenario = generate("starting_left_turn", 0)
    history = run(scenario, ExpertReplay(), "closed_loop_nonreactive_agents")
    far = dataclasses.replace(history, agent_pose=history.agent_pose + 1e4)
    incoming_north = scenario.map.path([i for i in scenario.map.lanes.ids if i.startswith("inN")])
    wrong_way = incoming_north[::-1]  # northwards along the southbound lane
    # backwards along the baseline per 1 s: 8 m -> 0, 4 m -> 0.5 (between 2 and 6 m), 1.5 m -> 1
    for speed, expected in ((8.0, 0.0), (4.0, 0.5), (1.5, 1.0)):
        assert closed_loop_metrics(with_ego(far, wrong_way, speed))["driving_direction_compliance"] == expected


def test_a_failing_planner_does_not_stop_the_run(following):
    scenario, _ = following
    history = run(scenario, Raises(), "closed_loop_nonreactive_agents")
    assert history.planner_failures == scenario.duration_steps
    assert np.isfinite(history.ego.pose).all()
    assert history.ego.speed_mps[0, -1] < 0.5  # it braked


def test_reactive_agents_react_to_the_ego():
    scenario = generate("high_lateral_acceleration", 0)  # a vehicle follows the ego in its lane
    standing = ConstantTurn(0.0, speed=0.0)
    reactive = run(scenario, standing, "closed_loop_reactive_agents")
    replay = run(scenario, standing, "closed_loop_nonreactive_agents")
    assert np.isfinite(reactive.agent_pose).all()
    assert replay.agent_speed[-1, 0] > 5.0  # the logged follower drives on (through the standing ego)
    assert reactive.agent_speed[-1, 0] < 0.5  # the reactive one stops behind it
    result = evaluate(reactive)
    assert result.metrics["no_ego_at_fault_collisions"] == 1.0


def test_baselines_score_plausibly_and_differently():
    scores = {}
    for planner in (ExpertReplay(), IDMFollower()):
        results = [
            evaluate(run(generate(name, 0), planner, "closed_loop_nonreactive_agents"))
            for name in ("starting_left_turn", "waiting_for_pedestrian_to_cross", "following_lane_with_lead")
        ]
        scores[planner.name] = np.mean([r.score for r in results])
    assert scores["idm_follower"] < scores["expert_replay"]
    assert scores["expert_replay"] > 0.9


def test_scenario_score_is_nuplans_formula():
    metrics = {
        "no_ego_at_fault_collisions": 1.0,
        "drivable_area_compliance": 1.0,
        "driving_direction_compliance": 0.5,
        "ego_is_making_progress": 1.0,
        "ego_progress_along_expert_route": 0.8,
        "time_to_collision_within_bound": 1.0,
        "speed_limit_compliance": 0.5,
        "ego_is_comfortable": 0.0,
    }
    multipliers = (
        "no_ego_at_fault_collisions",
        "drivable_area_compliance",
        "driving_direction_compliance",
        "ego_is_making_progress",
    )
    weights = {
        "ego_progress_along_expert_route": 5,
        "time_to_collision_within_bound": 5,
        "speed_limit_compliance": 4,
        "ego_is_comfortable": 2,
    }
    assert scenario_score(metrics, multipliers, weights) == pytest.approx(0.5 * (5 * 0.8 + 5 + 4 * 0.5 + 0) / 16)
    metrics["speed_limit_compliance"] = None  # nuPlan skips a None metric
    assert scenario_score(metrics, multipliers, weights) == pytest.approx(0.5 * (5 * 0.8 + 5 + 0) / 12)


def test_aggregation_is_nuplans():
    results = [
        ScenarioResult(f"s{i}", t, "c", "p", {}, score)
        for i, (t, score) in enumerate([("a", 1.0), ("a", 0.5), ("b", 0.0), ("a", 0.0), ("b", 1.0), ("c", 0.25)])
    ]
    table = aggregate(results)
    assert table["a"] == (pytest.approx(0.5), 3) and table["b"] == (pytest.approx(0.5), 2) and table["c"][1] == 1
    # types weighted by their scenario counts = the mean over all scenarios
    assert table["final_score"] == (pytest.approx(np.mean([1.0, 0.5, 0.0, 0.0, 1.0, 0.25])), 6)


def test_an_in_process_suite_run_leaves_the_process_settings_as_it_found_them():
    import logging

    import torch

    from nuplan_te_planner.runner.suite import PlannerSpec, run_suite

    package_logger = logging.getLogger("nuplan_te_planner")
    before = package_logger.level, torch.get_num_threads()
    results = run_suite(
        PlannerSpec("idm_follower"), ["open_loop_boxes"], types=["stopping_with_lead"], workers=1, progress=False
    )
    assert len(results) == 1
    assert (package_logger.level, torch.get_num_threads()) == before
