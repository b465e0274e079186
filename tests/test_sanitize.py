"""Bad input found by mutating Synth14 scenes: each case raised out of ``TEPlanner.plan`` or was repaired without a
word before; now the element is cleaned or dropped, the rest of the scene is planned with, and the repair is said."""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
import pytest

from nuplan_te_planner.planner import PlannerConfig, TEPlanner
from nuplan_te_planner.sanitize import clean_polylines, sanitize_scene
from nuplan_te_planner.scenarios import AgentSpec, make_scene
from nuplan_te_planner.scenarios.families import generate
from nuplan_te_planner.scene import PolylineSet

RULES = PlannerConfig(candidate_sources=("centerline",), forecast_mode="constant_velocity")


@pytest.fixture(scope="module")
def planner(model):
    return TEPlanner(model, config=RULES)


@pytest.fixture(scope="module")
def junction_scene():
    return generate("starting_left_turn", 0).scene(50)


def _with_point(polylines: PolylineSet, element: int, value) -> PolylineSet:
    points = polylines.points_xy.copy()
    points[polylines.starts[element]] = value
    return PolylineSet(points, polylines.starts)


def _assert_planned_and_said(planner, scene, words, caplog):
    with caplog.at_level(logging.WARNING, logger="nuplan_te_planner"):
        result = planner.plan(scene)
    trajectory = result.trajectory
    assert trajectory.is_finite() and trajectory.duration_s >= 8.0 - 1e-9
    assert np.allclose(trajectory.pose[0], scene.ego.current_pose)
    said = " ".join(result.report.reasons)
    assert words in said, said
    assert words in caplog.text
    return result


def test_clean_polylines_drops_bad_elements_and_repeated_points():
    lines = PolylineSet.from_arrays(
        [[[0, 0], [1, 0], [1, 0], [2, 0]], [[0, 0], [np.nan, 1]], [[5, 5], [5, 5]], [[0, 0], [1e9, 0]], [[3, 3]]]
    )
    cleaned, usable = clean_polylines(lines, 2)
    assert usable.tolist() == [True, False, False, False, False]
    np.testing.assert_array_equal(cleaned.element(0), [[0, 0], [1, 0], [2, 0]])
    assert len(cleaned) == 5  # indices kept


@pytest.mark.parametrize("layer", ["lane polygon", "lane centre line", "drivable area"])
def test_nan_in_map_geometry_drops_that_element_and_plans_with_the_rest(planner, junction_scene, layer, caplog):
    lanes = junction_scene.map.lanes
    if layer == "lane polygon":
        lanes = dataclasses.replace(lanes, polygons=_with_point(lanes.polygons, 3, [np.nan, 0.0]))
        map_context = dataclasses.replace(junction_scene.map, lanes=lanes)
    elif layer == "lane centre line":
        points = lanes.centerlines.points_xy.copy()
        points[lanes.centerlines.starts[2] : lanes.centerlines.starts[3]] = np.nan  # all of lane 2
        lanes = dataclasses.replace(lanes, centerlines=PolylineSet(points, lanes.centerlines.starts))
        map_context = dataclasses.replace(junction_scene.map, lanes=lanes)
    else:
        ring = _with_point(junction_scene.map.drivable_area, 0, [np.inf, 0.0])
        map_context = dataclasses.replace(junction_scene.map, drivable_area=ring)
    scene = dataclasses.replace(junction_scene, map=map_context)
    words = "drivable_area rings" if layer == "drivable area" else "dropped 1 lanes"
    result = _assert_planned_and_said(planner, scene, words, caplog)
    assert result.report.decision == "scored"


def test_a_one_point_lane_on_the_route_is_dropped(planner, junction_scene, caplog):
    lanes = junction_scene.map.lanes
    route_lane = int(np.flatnonzero(lanes.on_route)[0])
    arrays = [lanes.centerlines.element(i) for i in range(len(lanes))]
    arrays[route_lane] = arrays[route_lane][:1]
    lanes = dataclasses.replace(lanes, centerlines=PolylineSet.from_arrays(arrays))
    scene = dataclasses.replace(junction_scene, map=dataclasses.replace(junction_scene.map, lanes=lanes))
    _assert_planned_and_said(planner, scene, f"{lanes.ids[route_lane]}", caplog)


def test_duplicate_track_tokens_keep_the_first_agent_even_when_another_is_dropped(planner, caplog):
    scene = make_scene(
        ego_speed_mps=8.0,
        agents=[AgentSpec(30.0, 0.0, 0.0, 5.0), AgentSpec(30.0, 3.5, 0.0, 5.0), AgentSpec(50.0, 0.0, 0.0, 5.0)],
    )
    agents = scene.agents
    pose = agents.pose.copy()
    pose[-1, 2, 0] = np.nan  # the third agent must be dropped
    agents = dataclasses.replace(agents, pose=pose)
    object.__setattr__(agents, "track_tokens", ("a", "a", "b"))  # an adapter that bypassed the constructor's check
    scene = dataclasses.replace(scene, agents=agents)
    clean, messages = sanitize_scene(scene)
    assert clean.agents.track_tokens == ("a",)
    assert any("duplicate track tokens" in m for m in messages) and any("non-finite current" in m for m in messages)
    _assert_planned_and_said(planner, scene, "duplicate track tokens", caplog)


@pytest.mark.parametrize("field", ["acceleration", "steering", "past pose"])
def test_non_finite_ego_fields_other_than_the_current_state_are_repaired_and_said(planner, field, caplog):
    scene = make_scene(ego_speed_mps=8.0)
    ego = scene.ego
    if field == "acceleration":
        acceleration = ego.acceleration_body.copy()
        acceleration[-1, 0] = np.nan
        ego = dataclasses.replace(ego, acceleration_body=acceleration)
        words = "current acceleration is not finite"
    elif field == "steering":
        ego = dataclasses.replace(ego, steering_angle=np.full(len(ego.time_s), np.nan))
        words = "steering angle is not finite"
    else:
        pose = ego.pose.copy()
        pose[3:5] = np.nan
        ego = dataclasses.replace(ego, pose=pose)
        words = "2 past ego samples were not finite"
    scene = dataclasses.replace(scene, ego=ego)
    clean, _ = sanitize_scene(scene)
    assert np.isfinite(clean.ego.pose).all() and np.isfinite(clean.ego.acceleration_body).all()
    if field == "past pose":
        np.testing.assert_array_equal(clean.ego.pose[3], scene.ego.pose[5])  # the next sound sample
    result = _assert_planned_and_said(planner, scene, words, caplog)
    assert result.report.decision == "scored"


def test_non_finite_past_agent_samples_are_said(planner, caplog):
    scene = make_scene(ego_speed_mps=8.0, agents=[AgentSpec(30.0, 0.0, 0.0, 5.0)])
    velocity = scene.agents.velocity.copy()
    velocity[2:4, 0] = np.nan
    scene = dataclasses.replace(scene, agents=dataclasses.replace(scene.agents, velocity=velocity))
    _assert_planned_and_said(planner, scene, "2 non-finite past agent samples marked unobserved", caplog)


def test_a_non_finite_current_ego_state_is_the_callers_mistake():
    scene = make_scene(ego_speed_mps=8.0)
    pose = scene.ego.pose.copy()
    pose[-1, 1] = np.nan
    with pytest.raises(ValueError, match="current pose or velocity is not finite"):
        sanitize_scene(dataclasses.replace(scene, ego=dataclasses.replace(scene.ego, pose=pose)))
