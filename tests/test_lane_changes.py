"""Lane-change proposals (``ProposalConfig.lane_changes``) on Synth14's changing_lane map: two lanes of one
direction, the ego in the right one behind a slow vehicle, the left lane with a gap."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from nuplan_te_planner.model.checkpoint import load_gameformer, resolve_checkpoint
from nuplan_te_planner.planner import LANE_CHANGE_SOURCE, SHIPPED_CHECKPOINT_OPTIONS, PlannerConfig, TEPlanner
from nuplan_te_planner.runner.metrics import evaluate
from nuplan_te_planner.runner.planners import TEPlannerAdapter
from nuplan_te_planner.runner.simulation import run
from nuplan_te_planner.scenarios.families import generate
from nuplan_te_planner.scene import AgentsHistory
from nuplan_te_planner.scoring import (
    ProposalConfig,
    ScoringMap,
    centerline_proposal_rows,
    centerline_proposals,
    constant_velocity_forecasts,
)

DT = 0.1
STEPS = 80
LANE_WIDTH_M = 3.5  # Synth14's lanes
RANGE = ProposalConfig().lane_change_offset_range_m
MAX_HEADING = np.deg2rad(ProposalConfig().lane_change_max_heading_deg)


@pytest.fixture(scope="module")
def scenario():
    return generate("changing_lane", 2)


def test_the_lane_beside_the_egos_is_found_on_its_side(scenario):
    scene = scenario.scene(scenario.start_step)
    pose = scene.ego.current_pose
    scoring_map = ScoringMap(scene)
    # the ego starts in the right lane: the left one, 3.5 m to the left, and nothing to the right
    offsets, lane_ids = scoring_map.lanes_beside_route(pose[:2], RANGE, MAX_HEADING)
    assert offsets == pytest.approx([LANE_WIDTH_M])
    right_lane = scoring_map.lanes.ids[scoring_map.route_path.lane_index[0]]
    assert len(lane_ids) == 1 and lane_ids[0] != right_lane
    # from the left lane (the same pose moved 3.5 m left), the right one is beside it
    left = pose + np.array([-np.sin(pose[2]), np.cos(pose[2]), 0.0]) * LANE_WIDTH_M
    moved = replace(scene.ego, pose=scene.ego.pose + (left - pose)[None])
    from_left = ScoringMap(replace(scene, ego=moved))
    offsets, back = from_left.lanes_beside_route(left[:2], RANGE, MAX_HEADING)
    assert offsets == pytest.approx([-LANE_WIDTH_M])
    assert back == (right_lane,) and from_left.lanes.ids[from_left.route_path.lane_index[0]] == lane_ids[0]
    # a range that excludes the lane's width finds none; nor do lanes that are not on the route
    assert scoring_map.lanes_beside_route(pose[:2], (4.0, 5.0), MAX_HEADING)[1] == ()
    lanes = replace(scene.map.lanes, on_route=np.zeros_like(scene.map.lanes.on_route))
    off_route = ScoringMap(replace(scene, map=replace(scene.map, lanes=lanes)))
    assert off_route.lanes_beside_route(pose[:2], RANGE, MAX_HEADING)[1] == ()


def test_lane_change_proposals_end_in_the_lane_beside_and_leave_the_grid_as_it_was(scenario):
    scene = scenario.scene(scenario.start_step)
    scene = replace(scene, agents=AgentsHistory.empty(len(scene.ego.time_s)))  # an empty road
    scoring_map = ScoringMap(scene)
    forecasts = constant_velocity_forecasts(scene, STEPS, DT)
    grid = centerline_proposals(scene, scoring_map, forecasts, STEPS, DT, ProposalConfig())
    config = ProposalConfig(lane_changes=True)
    with_changes = centerline_proposals(scene, scoring_map, forecasts, STEPS, DT, config)
    rows = len(config.lateral_offsets_m) * len(config.speed_fractions)
    extra = len(config.speed_fractions)
    assert len(with_changes) == len(grid) + extra
    np.testing.assert_array_equal(with_changes[:rows], grid[:rows])  # the grid unchanged ...
    np.testing.assert_array_equal(with_changes[rows + extra :], grid[rows:])  # ... and the stop after it
    _, lateral = scoring_map.route_path.project(with_changes[rows : rows + extra, -1, :2])
    moved = np.linalg.norm(with_changes[rows : rows + extra, -1, :2] - with_changes[rows : rows + extra, 0, :2], axis=1)
    settled = moved > max(config.lane_change_settle_s * scene.ego.velocity_body[-1, 0], config.lane_change_settle_min_m)
    assert settled.any()
    assert lateral[settled] == pytest.approx(LANE_WIDTH_M, abs=0.05)  # in the left lane's centre once settled
    assert np.isfinite(with_changes).all()


@pytest.mark.parametrize("lane_changes", [False, True])
def test_with_lane_changes_the_centre_lines_alone_pass_the_slow_vehicle_in_closed_loop(scenario, lane_changes):
    """The shipped preset's forecasts with the centre-line proposals as the only candidates: without lane changes
    the ego follows the slow vehicle in its lane to the end; with them it passes it in the left lane, with no
    collision, as the expert does (its rear axle past the lanes' boundary: the grid's offsets of the new lane, within
    1 m of its centre, then decide by their progress)."""
    options = {**SHIPPED_CHECKPOINT_OPTIONS, "candidate_sources": ("centerline",), "precision": "32"}
    config = replace(PlannerConfig(**options), proposals=ProposalConfig(lane_changes=lane_changes))
    history = run(scenario, TEPlannerAdapter.build(None, config), "closed_loop_nonreactive_agents")
    result = evaluate(history)
    end_xy = history.ego.pose[0, -1, :2]  # rear axle, global
    scoring_map = ScoringMap(scenario.scene(scenario.start_step))
    _, lateral = scoring_map.route_path.project(end_xy[None])
    assert result.metrics["no_ego_at_fault_collisions"] == 1.0
    if lane_changes:
        assert LANE_WIDTH_M / 2 + 0.2 < lateral[0] < LANE_WIDTH_M + 1.1
        assert result.metrics["ego_progress_along_expert_route"] > 0.95
    else:
        assert abs(lateral[0]) < 0.6
        assert result.metrics["ego_progress_along_expert_route"] < 0.8


def test_a_lane_change_is_picked_only_where_it_beats_staying_by_its_cost(scenario):
    """Behind the slow vehicle a lane change scores 1 and staying 0.95 (progress): picked at its cost of 0.02, not
    at a cost above the difference; on an empty road the two score within centimetres of progress and the ego
    keeps its lane. The report names the lane change's rows."""
    options = {**SHIPPED_CHECKPOINT_OPTIONS, "candidate_sources": ("centerline",), "precision": "32"}
    model = load_gameformer(resolve_checkpoint(None))
    scene = scenario.scene(scenario.start_step)
    empty = replace(scene, agents=AgentsHistory.empty(len(scene.ego.time_s)))
    for frame, cost, picked in (
        (scene, 0.02, LANE_CHANGE_SOURCE),
        (scene, 0.2, "centerline"),
        (empty, 0.02, "centerline"),
    ):
        config = replace(PlannerConfig(**options), proposals=ProposalConfig(lane_changes=True, lane_change_cost=cost))
        report = TEPlanner(model, config=config).plan(frame).report
        sources = np.asarray(report.candidate_sources)
        assert (sources == LANE_CHANGE_SOURCE).sum() == len(ProposalConfig().speed_fractions)
        assert sources[report.chosen] == picked, (cost, report.scores.total)
        best_change = report.scores.total[sources == LANE_CHANGE_SOURCE].max()
        best_stay = report.scores.total[sources == "centerline"].max()
        assert (best_change - best_stay > 0.02) == (frame is scene)


def _moved_left(scene, metres: float):
    """``scene`` with the ego's whole history shifted ``metres`` to its left (its heading kept)."""
    pose = scene.ego.current_pose
    shift = np.array([-np.sin(pose[2]), np.cos(pose[2]), 0.0]) * metres
    return replace(scene, ego=replace(scene.ego, pose=scene.ego.pose + shift[None]))


def test_a_begun_lane_change_goes_on_where_a_fresh_decision_turns_back(scenario):
    """On an empty road, 1 m into a lane change to the left (the rear axle still in the right lane): staying and
    changing score within centimetres, so a fresh decision keeps the lane the rear axle is in (changing costs 0.02)
    and the ego turns back; with the lane change committed (the last step's ``lane_change_lane_id``) it goes on
    into the left lane, and the report names that lane for the next step."""
    options = {**SHIPPED_CHECKPOINT_OPTIONS, "candidate_sources": ("centerline",), "precision": "32"}
    model = load_gameformer(resolve_checkpoint(None))
    scene = scenario.scene(scenario.start_step)
    scene = _moved_left(replace(scene, agents=AgentsHistory.empty(len(scene.ego.time_s))), 1.0)
    left_lane = ScoringMap(scene).lanes_beside_route(scene.ego.current_pose[:2], RANGE, MAX_HEADING)[1][0]
    config = replace(PlannerConfig(**options), proposals=ProposalConfig(lane_changes=True))
    planner = TEPlanner(model, config=config)
    fresh = planner.plan(scene).report
    assert fresh.candidate_sources[fresh.chosen] == "centerline" and fresh.lane_change_lane_id is None
    committed = planner.plan(scene, left_lane).report
    assert committed.candidate_sources[committed.chosen] == LANE_CHANGE_SOURCE
    assert committed.lane_change_lane_id == left_lane
    np.testing.assert_array_equal(committed.scores.total, fresh.scores.total)  # the same candidates, scored alike
    # a lane change begun into the segment before goes on into this one (the lanes are cut along the road)
    scoring_map = ScoringMap(scene)
    follows = scoring_map.lanes_following
    before = [lane for lane in scoring_map.lanes.ids if lane != left_lane and left_lane in follows(lane, 1)]
    assert before, "the map's left lane has a segment before the one beside the ego"
    from_before = planner.plan(scene, before[0]).report
    assert from_before.chosen == committed.chosen and from_before.lane_change_lane_id == left_lane
    # a lane id that is not proposed (e.g. a lane change already done) commits to nothing; nor does the option off
    assert planner.plan(scene, "no such lane").report.chosen == fresh.chosen
    off = replace(config, proposals=replace(config.proposals, lane_change_commitment=False))
    assert TEPlanner(model, config=off).plan(scene, left_lane).report.chosen == fresh.chosen


def test_no_lane_change_starts_below_the_minimum_speed_but_a_begun_one_goes_on(scenario):
    scene = scenario.scene(scenario.start_step)
    scoring_map = ScoringMap(scene)
    forecasts = constant_velocity_forecasts(scene, STEPS, DT)
    left_lane = scoring_map.lanes_beside_route(scene.ego.current_pose[:2], RANGE, MAX_HEADING)[1][0]
    speed = float(scene.ego.velocity_body[-1, 0])
    assert speed > 3.0
    for min_speed, committed, lane_changes in (
        (0.0, None, True),
        (speed + 1.0, None, False),
        (speed + 1.0, left_lane, True),
    ):
        config = ProposalConfig(lane_changes=True, lane_change_min_speed_mps=min_speed)
        rows = centerline_proposal_rows(scene, scoring_map, forecasts, STEPS, DT, config, committed_lane_id=committed)
        poses, target_lane = rows
        assert len(target_lane) == len(poses)
        # one row of the grid's speeds into the left lane, or none; every other proposal changes no lane
        assert sorted(set(target_lane)) == (["", left_lane] if lane_changes else [""])
        assert (target_lane != "").sum() == (len(config.speed_fractions) if lane_changes else 0)
