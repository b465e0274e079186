"""The route path and the centre-line proposals through a junction turn (Synth14's starting_left_turn map)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from nuplan_te_planner.control import PACIFICA
from nuplan_te_planner.scenarios.families import generate
from nuplan_te_planner.scene import AgentsHistory, Scene
from nuplan_te_planner.scoring import ProposalConfig, ScoringMap, centerline_proposals, constant_velocity_forecasts

DT = 0.1
STEPS = 40
TURN = "xSW_l0"  # the route's left turn at the junction
STRAIGHT = "xSN_l0"  # the straight connector it overlaps, off the route


@pytest.fixture(scope="module")
def scenario():
    return generate("starting_left_turn", 0)


def scene_at(scenario, pose, speed_mps: float) -> Scene:
    """The scenario's map and route around an ego standing in for the expert at ``pose`` (rear axle, global) and
    ``speed_mps``, with no other agents."""
    expert = scenario.expert_history(scenario.start_step)
    steps = len(expert.time_s)
    ego = replace(
        expert,
        pose=np.repeat(np.asarray(pose, dtype=np.float64)[None], steps, axis=0),
        velocity_body=np.repeat(np.array([[speed_mps, 0.0]]), steps, axis=0),
        acceleration_body=np.zeros((steps, 2)),
        steering_angle=np.zeros(steps),
    )
    return scenario.scene(scenario.start_step, ego=ego, agents=AgentsHistory.empty(steps))


def lane_ids(scene: Scene, indices) -> list:
    return [scene.map.lanes.ids[int(i)] for i in np.atleast_1d(indices)]


def test_route_path_stays_on_the_turn_where_the_ego_drifts_onto_the_straight_connector(scenario):
    # the rear axle has drifted to the outside of the left turn: only the straight connector (and the crossing
    # connectors) contain it; the turn's centre line is within 2 m
    pose = np.array([-115.5, 3.6, 1.85])
    scene = scene_at(scenario, pose, 4.4)
    scoring_map = ScoringMap(scene)
    containing = lane_ids(scene, np.flatnonzero(scoring_map.lanes_containing(pose[None, :2])[0]))
    assert STRAIGHT in containing and TURN not in containing
    path = scoring_map.route_path
    assert lane_ids(scene, path.lane_index[0]) == [TURN]
    ahead = path.lane_index[path.arc_m < 40.0]
    assert scene.map.lanes.on_route[ahead].all(), lane_ids(scene, np.unique(ahead))


def test_route_path_keeps_a_lane_that_contains_the_ego_when_none_on_the_route_is_near(scenario):
    # on the road straight ahead past the junction, far from the turn: the ego has left the route for good
    pose = np.array([-115.1, 20.0, np.pi / 2])
    scene = scene_at(scenario, pose, 5.0)
    scoring_map = ScoringMap(scene)
    path = scoring_map.route_path
    containing = np.flatnonzero(scoring_map.lanes_containing(pose[None, :2])[0])
    assert path.lane_index[0] in containing
    assert not scene.map.lanes.on_route[path.lane_index[0]]


def test_route_path_headings_are_continuous_along_a_turn(scenario):
    scene = scene_at(scenario, (-115.1, -5.0, np.pi / 2), 5.0)
    path = ScoringMap(scene).route_path
    s = np.linspace(0.0, 60.0, 1201)  # 5 cm apart
    _, heading = path.sample(s)
    assert np.abs(np.diff(heading)).max() < 0.02  # rad per 5 cm: no jump at the polyline's vertices
    assert heading[-1] - heading[0] == pytest.approx(np.pi / 2, abs=0.1)  # a left turn, unwrapped
    assert path.curvature(s).max() > 0.02  # left-positive curvature on the turn


@pytest.mark.parametrize("ego_offset_m", [-1.5, 0.0, 1.0])
def test_proposals_at_the_speed_limit_keep_it_around_the_turn(scenario, ego_offset_m):
    """At the speed limit with no leader the IDM keeps the speed: each proposal, offset sideways from the turn's
    centre line, must cover ``speed x dt`` per step, inside and outside the turn, without jumps at vertices."""
    on_turn = scene_at(scenario, (-115.1, -5.0, np.pi / 2), 5.0)
    path = ScoringMap(on_turn).route_path
    s_turn = float(path.arc_m[np.flatnonzero(np.array(lane_ids(on_turn, path.lane_index)) == TURN)[3]])
    xy, heading = path.sample(np.array([s_turn]))
    xy = xy[0] + ego_offset_m * np.array([-np.sin(heading[0]), np.cos(heading[0])])
    limit = float(np.interp(s_turn, path.arc_m, path.speed_limit_mps))
    scene = scene_at(scenario, (xy[0], xy[1], heading[0]), limit)
    scoring_map = ScoringMap(scene)
    forecasts = constant_velocity_forecasts(scene, STEPS, DT)
    config = ProposalConfig(max_lateral_acceleration_mps2=None)  # PDM-Closed's: no slowing for the curve
    proposals = centerline_proposals(scene, scoring_map, forecasts, STEPS, DT, config)
    at_limit = np.flatnonzero(np.tile(np.asarray(config.speed_fractions), len(config.lateral_offsets_m)) == 1.0)
    step_m = np.linalg.norm(np.diff(proposals[at_limit, :, :2], axis=1), axis=-1)  # (offsets, STEPS)
    # the lateral blend into the proposal's offset adds at most ~1 m/s across; the rest is along the proposal
    np.testing.assert_allclose(step_m / DT, limit, rtol=0.03)
    assert np.abs(np.diff(step_m, axis=1)).max() / DT < 0.1 * limit


def lateral_acceleration_on_path(path, proposals: np.ndarray) -> np.ndarray:
    """``(P, STEPS)`` speed^2 x the route path's curvature (heading change over 4 m) where each proposal is."""
    speed = np.linalg.norm(np.diff(proposals[:, :, :2], axis=1), axis=-1) / DT
    s, _ = path.project(proposals[:, 1:, :2].reshape(-1, 2))
    s = s.reshape(speed.shape)
    _, ahead = path.sample(s + 2.0)
    _, behind = path.sample(s - 2.0)
    return speed**2 * np.abs(ahead - behind) / 4.0


@pytest.mark.parametrize("start_y, speed_mps", [(-30.0, 8.0), (-20.0, 8.0), (-10.0, 6.0)])
def test_proposals_slow_down_for_the_turn(scenario, start_y, speed_mps):
    """At 8 m/s into a junction turn of about 10 m radius the tracker swings a metre wide, off the road (Synth14
    tuning seeds 61 and 95 of starting_left_turn): the proposals' desired speed is capped on the curve (3 m/s^2
    laterally, braking at 0.5 m/s^2 from where it is ahead). The IDM follows the cap softly: at most about
    3.6 m/s^2 at the sharpest point (where it comes too fast to brake gently) against 7.4-11.5 for PDM-Closed's
    grid."""
    scene = scene_at(scenario, (-115.1, start_y, np.pi / 2), speed_mps)
    scoring_map = ScoringMap(scene)
    forecasts = constant_velocity_forecasts(scene, STEPS, DT)
    config = ProposalConfig()
    grid = len(config.lateral_offsets_m) * len(config.speed_fractions)
    capped = centerline_proposals(scene, scoring_map, forecasts, STEPS, DT, config)[:grid]
    free = centerline_proposals(
        scene, scoring_map, forecasts, STEPS, DT, replace(config, max_lateral_acceleration_mps2=None)
    )[:grid]
    lateral_capped = lateral_acceleration_on_path(scoring_map.route_path, capped).max(axis=1)
    lateral_free = lateral_acceleration_on_path(scoring_map.route_path, free).max(axis=1)
    assert lateral_capped.max() < 4.0 and lateral_free.max() > 7.0
    # the slow proposals are under the cap anyway: unchanged
    slow = np.flatnonzero(np.tile(np.asarray(config.speed_fractions), len(config.lateral_offsets_m)) <= 0.2)
    np.testing.assert_allclose(capped[slow], free[slow])
    # it brakes for the curve no harder than the IDM's comfortable deceleration
    speed = np.linalg.norm(np.diff(capped[:, :, :2], axis=1), axis=-1) / DT
    fast = np.flatnonzero(np.tile(np.asarray(config.speed_fractions), len(config.lateral_offsets_m)) >= 0.8)
    assert (np.diff(speed[fast], axis=1) / DT).min() > -config.comfortable_deceleration_mps2


def test_one_proposal_brakes_to_a_standstill_where_the_others_drive_on(scenario):
    """PDM-Closed's grid never stops on a free road; the extra proposal on the route path brakes at
    ``stop_deceleration_mps2`` to a standstill, so that yielding to an agent that is no IDM leader is a candidate."""
    scene = scene_at(scenario, (-115.1, -30.0, np.pi / 2), 6.0)
    scoring_map = ScoringMap(scene)
    forecasts = constant_velocity_forecasts(scene, STEPS, DT)
    config = ProposalConfig()
    proposals = centerline_proposals(scene, scoring_map, forecasts, STEPS, DT, config)
    grid = len(config.lateral_offsets_m) * len(config.speed_fractions)
    assert proposals.shape == (grid + 1, STEPS + 1, 3)
    speed = np.linalg.norm(np.diff(proposals[:, :, :2], axis=1), axis=-1) / DT
    stop_distance = 6.0**2 / (2 * config.stop_deceleration_mps2)
    travelled = np.linalg.norm(proposals[-1, -1, :2] - proposals[-1, 0, :2])
    assert travelled == pytest.approx(stop_distance, rel=0.05) and speed[-1, -5:].max() < 1e-6
    assert speed[:grid, -1].min() > 1.0  # the grid's slowest drives on at 20% of the limit
    plain = centerline_proposals(scene, scoring_map, forecasts, STEPS, DT, replace(config, stop_deceleration_mps2=None))
    np.testing.assert_array_equal(plain, proposals[:grid])


def test_a_yielding_proposal_stops_short_of_where_an_agent_will_cross(scenario):
    """A pedestrian 25 m ahead walks across the route path: one more proposal drives on and stops in front of the
    place it crosses; with nobody crossing there is none, and with the pedestrian walking along the path (a leader
    of the grid's IDM, not a crossing) neither."""
    from nuplan_te_planner.scene import AgentType
    from nuplan_te_planner.scoring import AgentForecasts

    scene = scene_at(scenario, (-115.1, -60.0, np.pi / 2), 6.0)
    scoring_map = ScoringMap(scene)
    config = ProposalConfig()
    grid = len(config.lateral_offsets_m) * len(config.speed_fractions) + 1
    steps = 2 * STEPS  # 8 s: the yielding proposal has come to its standstill
    t = np.arange(steps + 1) * DT

    def walker(heading: float) -> AgentForecasts:
        start = np.array([-115.1 - 6.0, -35.0]) if heading == 0.0 else np.array([-115.1, -35.0])
        xy = start + 1.4 * t[:, None] * np.array([np.cos(heading), np.sin(heading)])
        pose = np.concatenate([xy, np.full((len(t), 1), heading)], -1)[None, None]
        return AgentForecasts(
            ("walker",),
            np.array([int(AgentType.PEDESTRIAN)]),
            np.array([[0.7, 0.7]]),
            pose,
            np.full((1, 1, len(t)), 1.4),
            np.ones((1, 1)),
            np.zeros(1, dtype=bool),
        )

    crossing = centerline_proposals(scene, scoring_map, walker(0.0), steps, DT, config)
    assert crossing.shape[0] == grid + 1
    yielding = crossing[-1]
    path = scoring_map.route_path
    s_end = path.project(yielding[-1:, :2])[0][0]
    s_walk = path.project(np.array([[-115.1, -35.0]]))[0][0]
    front = s_end + PACIFICA.front_length_m
    assert s_walk - 6.0 < front < s_walk - 0.5  # stopped in front of the crossing, not in it
    assert np.linalg.norm(yielding[-1, :2] - yielding[-2, :2]) / DT < 0.2  # all but stopped
    nobody = constant_velocity_forecasts(scene, steps, DT)
    assert centerline_proposals(scene, scoring_map, nobody, steps, DT, config).shape[0] == grid
    along = centerline_proposals(scene, scoring_map, walker(np.pi / 2), steps, DT, config)
    assert along.shape[0] == grid


def test_the_left_turn_at_speed_stays_on_the_road_in_closed_loop():
    """Synth14 tuning seed 61 of starting_left_turn (no one to yield to): without the curve cap the ego entered the
    turn at 8 m/s, swung 1.3 m wide, every candidate left the drivable area, and the stopping fallback braked it
    off the road (NR-CLS 0: drivable area and comfort)."""
    from nuplan_te_planner.planner import SHIPPED_CHECKPOINT_OPTIONS, PlannerConfig
    from nuplan_te_planner.runner import metrics
    from nuplan_te_planner.runner.planners import TEPlannerAdapter
    from nuplan_te_planner.runner.simulation import run

    planner = TEPlannerAdapter.build(None, PlannerConfig(**SHIPPED_CHECKPOINT_OPTIONS))
    result = metrics.evaluate(run(generate("starting_left_turn", 61), planner, "closed_loop_nonreactive_agents"))
    assert result.metrics["drivable_area_compliance"] == 1.0
    assert result.metrics["ego_is_comfortable"] == 1.0
