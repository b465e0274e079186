"""Synth14: every family generates valid, deterministic scenarios; the expert itself scores well."""

from __future__ import annotations

import pathlib

import numpy as np
import pytest
import shapely
import yaml

from nuplan_te_planner.control import PACIFICA
from nuplan_te_planner.runner.metrics import evaluate
from nuplan_te_planner.runner.planners import ExpertReplay
from nuplan_te_planner.runner.simulation import run
from nuplan_te_planner.scenarios.families import FAMILIES, generate
from nuplan_te_planner.scenarios.scenario import LOG_STATES
from nuplan_te_planner.scoring.geometry import box_corners, polygons_overlap

SHARED = pathlib.Path(__file__).resolve().parents[2] / "shared"
TYPES = sorted(FAMILIES)


def test_one_family_per_test14_type():
    split = SHARED / "nuplan" / "splits" / "test14-random.yaml"
    if not split.is_file():
        pytest.skip(f"the Test14 split file is not at {split} (../shared is not beside this checkout)")
    assert set(FAMILIES) == set(yaml.safe_load(split.read_text())["scenario_types"])


@pytest.mark.parametrize("name", TYPES)
@pytest.mark.parametrize("seed", [0, 3, 7, 11])
def test_scenarios_are_valid(name, seed):
    scenario = generate(name, seed)
    # what the sample export relies on to skip a scenario whose files exist without generating it
    assert scenario.token == f"{name}_{seed}" and len(scenario.time_s) == LOG_STATES
    lanes = scenario.map.lanes
    ids = set(lanes.ids)
    # lanes connected: successors exist and start where their predecessor ends
    for i, successors in enumerate(lanes.successor_ids):
        for succ in successors:
            assert succ in ids
            gap = np.linalg.norm(lanes.centerlines.element(i)[-1] - scenario.map.centerline(succ)[0])
            assert gap < 0.5, (lanes.ids[i], succ, gap)
    # the route is a chain of roadblocks linked by lane successors
    block_of = dict(zip(lanes.ids, lanes.roadblock_ids))
    links = {(block_of[a], block_of[b]) for a, succ in zip(lanes.ids, lanes.successor_ids) for b in succ}
    route = scenario.route_roadblock_ids
    assert all((a, b) in links for a, b in zip(route[:-1], route[1:]))
    # the expert's log stays on the drivable area
    drivable = shapely.union_all([shapely.Polygon(r) for r in _rings(scenario.map.drivable_area)])
    pose = scenario.ego.pose[scenario.start_step : scenario.end_step + 1]
    center = pose[:, :2] + PACIFICA.rear_axle_to_center_m * np.stack([np.cos(pose[:, 2]), np.sin(pose[:, 2])], -1)
    corners = box_corners(center, pose[:, 2], PACIFICA.length_m, PACIFICA.width_m).reshape(-1, 2)
    assert shapely.distance(drivable, shapely.points(corners)).max() <= 0.3
    # nobody starts overlapping anybody (the ego included)
    s = scenario.start_step
    boxes = [box_corners(center[0], pose[0, 2], PACIFICA.length_m, PACIFICA.width_m)]
    agents = scenario.agents
    boxes += list(box_corners(agents.pose[s, :, :2], agents.pose[s, :, 2], agents.size[s, :, 0], agents.size[s, :, 1]))
    boxes = np.array(boxes)
    n = len(boxes)
    i, j = np.triu_indices(n, 1)
    assert not polygons_overlap(boxes[i], boxes[j]).any()
    assert np.isfinite(scenario.ego.pose).all() and np.isfinite(agents.pose).all()


def _rings(polylines):
    return [polylines.element(i) for i in range(len(polylines))]


@pytest.mark.parametrize("name", TYPES)
def test_same_seed_same_scenario_other_seed_differs(name):
    a, b, c = generate(name, 5), generate(name, 5), generate(name, 6)
    assert np.array_equal(a.ego.pose, b.ego.pose) and np.array_equal(a.agents.pose, b.agents.pose)
    assert a.map.lanes.ids == b.map.lanes.ids
    assert not np.array_equal(a.ego.pose, c.ego.pose)


@pytest.mark.parametrize("name", TYPES)
def test_replayed_expert_scores_above_0_9_non_reactive(name):
    for seed in (0, 1, 2):
        result = evaluate(run(generate(name, seed), ExpertReplay(), "closed_loop_nonreactive_agents"))
        assert result.score > 0.9, (name, seed, result.metrics)


def test_unknown_family_is_a_clear_error():
    with pytest.raises(KeyError, match="unknown scenario type"):
        generate("flying_car", 0)


def test_the_city_grid_is_as_dense_as_recorded_urban_traffic():
    from nuplan_te_planner.scenarios.city_grid import city_grid_scene
    from nuplan_te_planner.scene import AgentType
    from nuplan_te_planner.scoring.geometry import box_corners, polygons_overlap

    scene = city_grid_scene()
    ego = scene.ego.current_pose
    lanes = scene.map.lanes
    near = lanes.centerlines.min_distance_to(ego[:2]) <= 60.0
    assert 50 <= near.sum() <= 75 and lanes.is_connector[near].sum() >= 24  # connectors of several junctions
    assert len(scene.agents) == 45
    kinds = set(scene.agents.agent_type.tolist())
    assert kinds == {int(k) for k in AgentType}
    now = scene.agents.pose[-1]
    assert (np.linalg.norm(now[:, :2] - ego[:2], axis=1) <= 80.0).all()
    assert len(scene.map.crosswalks) >= 4 and len(scene.map.drivable_area) >= 100
    connectors_on_route = [r for r in scene.route_roadblock_ids if "_x" in r]
    assert len(connectors_on_route) == 2  # the route crosses two junctions
    # nobody stands on the ego
    ego_box = box_corners(ego[None, :2], ego[None, 2], 5.2, 2.3)
    boxes = box_corners(now[:, :2], now[:, 2], scene.agents.size[-1][:, 0], scene.agents.size[-1][:, 1])
    assert not polygons_overlap(np.repeat(ego_box, len(boxes), 0), boxes).any()
