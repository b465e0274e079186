"""nuPlan's metrics on hand-built scenes and candidates (LQR + bicycle rollouts, constant-velocity agents)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from nuplan_te_planner.control import EgoDynamicState, simulate_tracking
from nuplan_te_planner.scenarios import AgentSpec, RoadSpec, make_scene
from nuplan_te_planner.scene import AgentType, TrafficLightStatus
from nuplan_te_planner.scoring import (
    AgentForecasts,
    CandidateScorer,
    MapConfig,
    ScorerConfig,
    ScoringMap,
    constant_velocity_forecasts,
    model_forecasts,
)

DT = 0.1


def profile(speed0: float, accel: float = 0.0, y_rate: float = 0.0, y_start: float = 0.0, x_start: float = 0.0):
    """Rear-axle poses over 8 s: along +x from speed0 with a constant acceleration (stopping at 0), drifting
    sideways at y_rate [m/s]."""
    t = np.arange(81) * DT
    stop = np.inf if accel >= 0 else speed0 / -accel
    tt = np.minimum(t, stop)
    x = x_start + speed0 * tt + 0.5 * accel * tt**2
    y = y_start + y_rate * t
    heading = np.full_like(t, np.arctan2(y_rate, max(speed0, 1e-3))) if y_rate else np.zeros_like(t)
    heading[0] = 0.0
    return np.stack([x, y, heading], axis=1)


def score(scene, candidates, forecasts=None, config=None):
    config = config or ScorerConfig()
    ego = scene.ego
    state = EgoDynamicState(ego.current_pose, float(ego.velocity_body[-1, 0]))
    rollout = simulate_tracking(np.stack(candidates), state, int(round(config.horizon_s / DT)))
    forecasts = forecasts if forecasts is not None else constant_velocity_forecasts(scene, 40, DT)
    return CandidateScorer(config).score(rollout, forecasts, ScoringMap(scene))


def test_rear_ending_a_stopped_car_scores_zero_and_braking_does_not():
    scene = make_scene(ego_speed_mps=10.0, agents=[AgentSpec(25.0, 0.0, 0.0, 0.0)])
    result = score(scene, [profile(10.0), profile(10.0, accel=-4.0)])
    assert result.metrics["no_ego_at_fault_collisions"].tolist() == [0.0, 1.0]
    assert result.total[0] == 0.0 and result.total[1] > 0.5
    assert result.time_to_at_fault_collision_s[0] < 2.0 and np.isinf(result.time_to_at_fault_collision_s[1])


def test_being_rear_ended_is_not_at_fault():
    scene = make_scene(ego_speed_mps=5.0, agents=[AgentSpec(-7.0, 0.0, 0.0, 12.0)])
    result = score(scene, [profile(5.0)])
    assert result.metrics["no_ego_at_fault_collisions"][0] == 1.0


def test_object_collision_costs_half():
    scene = make_scene(ego_speed_mps=8.0, agents=[AgentSpec(20.0, 0.0, 0.0, 0.0, AgentType.STATIC_OBJECT, 0.5, 0.5)])
    assert score(scene, [profile(8.0)]).metrics["no_ego_at_fault_collisions"][0] == 0.5


def test_leaving_the_drivable_area_scores_zero():
    scene = make_scene(ego_speed_mps=10.0)
    result = score(scene, [profile(10.0), profile(10.0, y_rate=-1.5)])
    assert result.metrics["drivable_area_compliance"].tolist() == [1.0, 0.0]
    assert result.total[1] == 0.0 < result.total[0]


@pytest.mark.parametrize("speed, expected", [(10.0, 0.0), (4.0, 0.5), (1.5, 1.0)])
def test_driving_against_traffic_costs_what_nuplan_charges(speed, expected):
    road = RoadSpec(lanes=1, opposite_lanes=1)
    scene = make_scene(ego_xy=(0.0, 3.5), ego_speed_mps=speed, road=road)
    result = score(scene, [profile(speed, y_start=3.5)])
    # one second of driving along -baseline: 10 m -> 0, 4 m -> 0.5 (between 2 and 6 m), 1.5 m -> 1
    assert result.metrics["driving_direction_compliance"][0] == expected


def test_faster_safe_progress_scores_higher():
    scene = make_scene(ego_speed_mps=10.0)
    result = score(scene, [profile(10.0), profile(10.0, accel=-1.0)])
    assert result.metrics["ego_progress"][0] == 1.0
    assert result.metrics["ego_progress"][1] == pytest.approx(result.progress_m[1] / result.progress_m[0], rel=1e-6)
    assert result.total[0] > result.total[1]


def test_progress_on_route_only_stops_counting_where_a_candidate_leaves_the_route():
    scene = make_scene(ego_speed_mps=10.0, road=RoadSpec(lanes=1, opposite_lanes=1))
    candidates = [profile(10.0), profile(10.0, y_rate=1.5)]  # on the route lane; into the oncoming one at ~1.2 s
    anywhere = score(scene, candidates)
    on_route = score(scene, candidates, config=ScorerConfig(progress_on_route_only=True))
    assert on_route.progress_m[0] == anywhere.progress_m[0] > 35.0  # 4 s at 10 m/s, never off the route
    assert anywhere.progress_m[1] > 0.95 * anywhere.progress_m[0]  # projected on the route path from the other lane
    assert 8.0 < on_route.progress_m[1] < 0.4 * on_route.progress_m[0]  # only the metres before it left


# nuPlan: 1 - sum(overspeed over the 41 states) * dt / (2.23 m/s * 4 s)
@pytest.mark.parametrize("speed, expected", [(16.0, 1.0 - 41 * 0.1 * 1.0 / (2.23 * 4.0)), (20.0, 0.0), (14.0, 1.0)])
def test_speed_limit_compliance_is_nuplans_formula(speed, expected):
    scene = make_scene(ego_speed_mps=speed, road=RoadSpec(speed_limit_mps=15.0))
    result = score(scene, [profile(speed)])
    assert result.metrics["speed_limit_compliance"][0] == pytest.approx(expected, abs=1e-6)


def test_hard_braking_is_not_comfortable():
    scene = make_scene(ego_speed_mps=12.0)
    result = score(scene, [profile(12.0), profile(12.0, accel=-6.0)])
    assert result.metrics["ego_is_comfortable"].tolist() == [1.0, 0.0]


def test_closing_in_fast_on_a_slow_car_violates_ttc():
    scene = make_scene(ego_speed_mps=12.0, agents=[AgentSpec(16.0, 0.0, 0.0, 4.0)])
    result = score(scene, [profile(12.0, accel=-4.0), profile(4.0)])
    assert result.metrics["time_to_collision_within_bound"][1] == 1.0
    assert result.metrics["time_to_collision_within_bound"][0] == 0.0


def test_red_light_on_the_route_is_an_obstacle():
    road = RoadSpec(junction_at_m=30.0, junction_light=TrafficLightStatus.RED)
    scene = make_scene(ego_speed_mps=8.0, road=road)
    result = score(scene, [profile(8.0), profile(8.0, accel=-(8.0**2) / (2 * 24.0))])
    assert result.metrics["no_ego_at_fault_collisions"].tolist() == [0.0, 1.0]
    green = make_scene(ego_speed_mps=8.0, road=RoadSpec(junction_at_m=30.0))
    assert score(green, [profile(8.0)]).metrics["no_ego_at_fault_collisions"][0] == 1.0


def stopped_ahead_or_aside(probability, worst_case=False) -> AgentForecasts:
    """One car with two modes over 4 s: stopped 25 m ahead in the ego's lane, or 20 m aside."""
    t = np.arange(41) * DT
    in_lane = np.stack([np.full_like(t, 25.0), np.zeros_like(t), np.zeros_like(t)], -1)
    aside = in_lane + np.array([0.0, -20.0, 0.0])
    return AgentForecasts(
        ("a",),
        np.array([AgentType.VEHICLE]),
        np.array([[4.6, 1.9]]),
        np.stack([in_lane, aside])[None],
        np.zeros((1, 2, 41)),
        np.array([probability]),
        np.array([True]),
        worst_case,
    )


def test_weighted_forecasts_give_the_expected_collision_score():
    scene = make_scene(ego_speed_mps=10.0)
    result = score(scene, [profile(10.0)], forecasts=stopped_ahead_or_aside([0.3, 0.7]))
    assert result.metrics["no_ego_at_fault_collisions"][0] == pytest.approx(0.7)


def test_worst_case_forecasts_count_a_collision_in_any_mode():
    scene = make_scene(ego_speed_mps=10.0)
    candidates = [profile(10.0), profile(10.0, accel=-4.0)]
    expected = score(scene, candidates, forecasts=stopped_ahead_or_aside([0.5, 0.5]))
    worst = score(scene, candidates, forecasts=stopped_ahead_or_aside([0.1, 0.9], worst_case=True))
    assert expected.metrics["no_ego_at_fault_collisions"].tolist() == [0.5, 1.0]
    assert worst.metrics["no_ego_at_fault_collisions"].tolist() == [0.0, 1.0]
    assert worst.metrics["time_to_collision_within_bound"][0] == 0.0
    assert worst.time_to_at_fault_collision_s[0] < 2.0 and np.isinf(worst.time_to_at_fault_collision_s[1])


def test_hedged_forecasts_are_the_most_likely_mode_and_constant_velocity():
    scene = make_scene(ego_speed_mps=10.0, agents=[AgentSpec(20.0, 3.5, 0.0, 8.0), AgentSpec(-15.0, 0.0, 0.0, 9.0)])
    steps = 40
    # the model predicted agent 0 (feature row 0) swerving into the ego's lane, 6 modes, mode 2 the most likely
    local = np.zeros((1, 6, 80, 2))
    local[0, :, :, 0] = 20.0 + 8.0 * np.arange(1, 81) * DT
    local[0, 2, :, 1] = np.linspace(3.5, 0.0, 80)
    local[0, [0, 1, 3, 4, 5], :, 1] = 3.5
    logits = np.array([[0.0, 0.1, 2.0, 0.0, -1.0, 0.3]])
    neighbor_index = np.array([0, -1])
    likely = model_forecasts(scene, neighbor_index, local, logits, "most_likely", steps, DT)
    hedged = model_forecasts(scene, neighbor_index, local, logits, "hedged", steps, DT)
    constant = constant_velocity_forecasts(scene, steps, DT)
    assert hedged.worst_case and not likely.worst_case
    assert hedged.pose.shape == (2, 2, steps + 1, 3)
    np.testing.assert_array_equal(hedged.pose[:, 0], likely.pose[:, 0])  # the model's agent: its most likely mode
    np.testing.assert_array_equal(hedged.pose[0, 1], constant.pose[0, 0])  # ... and its constant-velocity future
    np.testing.assert_array_equal(hedged.pose[1, 1], constant.pose[1, 0])  # the other: constant velocity only
    np.testing.assert_allclose(hedged.probability.sum(axis=1), 1.0)
    assert hedged.from_model.tolist() == [True, False]


def test_model_forecasts_never_roll_a_vehicle_back_but_let_a_pedestrian_walk_back():
    # a standing car 12 m ahead and a pedestrian beside the road; the model predicts both creeping 1 m forward over
    # 1.5 s and then 1.5 m back (the drift of a learned model on standing agents)
    scene = make_scene(
        ego_speed_mps=4.0,
        agents=[AgentSpec(12.0, 0.0, 0.0, 0.0), AgentSpec(8.0, 6.0, 0.0, 0.0, AgentType.PEDESTRIAN, 0.5, 0.5)],
    )
    steps = 40
    t = np.arange(1, 81) * DT
    drift = np.where(t <= 1.5, t / 1.5, 1.0 - 1.5 * np.clip((t - 1.5) / 2.5, 0.0, 1.0))  # [m] along +x
    local = np.zeros((2, 6, 80, 2))
    local[0, :, :, 0] = 12.0 + drift
    local[1, :, :, 0] = 8.0 + drift
    local[1, :, :, 1] = 6.0
    logits = np.zeros((2, 6))
    forecasts = model_forecasts(scene, np.array([0, 1]), local, logits, "most_likely", steps, DT)
    car, pedestrian = forecasts.pose[0, 0], forecasts.pose[1, 0]
    assert np.all(np.diff(car[:, 0]) >= 0.0)  # the car waits where it stopped
    assert car[-1, 0] == pytest.approx(13.0, abs=1e-9)
    np.testing.assert_allclose(car[:, 2], 0.0)  # and keeps its heading
    assert pedestrian[-1, 0] == pytest.approx(8.0 + drift[steps - 1])  # the pedestrian walks back
    assert forecasts.speed_mps[0, 0, 16:].max() == pytest.approx(0.0)


def test_map_cache_shares_geometry_between_steps_with_the_same_map_and_rebuilds_on_any_change():

    from nuplan_te_planner.scoring import ScoringMapCache

    road = RoadSpec(junction_at_m=30.0, junction_light=TrafficLightStatus.RED)
    scene = make_scene(ego_speed_mps=8.0, road=road)
    later = make_scene(ego_xy=(5.0, 0.0), ego_speed_mps=8.0, road=road)  # the ego has moved, the map has not
    cache = ScoringMapCache(size=2)
    first, second = cache.get(scene), cache.get(later)
    assert second.geometry is first.geometry and (cache.hits, cache.misses) == (1, 1)
    # the per-step parts are the step's own (route path, red lights from the step's light states)
    assert second.route_path is not first.route_path
    assert second.route_path.project(later.ego.current_pose[None, :2])[0][0] == pytest.approx(5.0)
    assert len(second.red_light_corners) == len(ScoringMap(later).red_light_corners) > 0
    green = make_scene(ego_speed_mps=8.0, road=RoadSpec(junction_at_m=30.0))  # same elements, the light is green
    assert cache.get(green).geometry is first.geometry and len(cache.get(green).red_light_corners) == 0
    # the same ids with moved geometry (or another config) are another map
    lanes = scene.map.lanes
    moved = dataclasses.replace(
        lanes, centerlines=dataclasses.replace(lanes.centerlines, points_xy=lanes.centerlines.points_xy + [0.0, 0.01])
    )
    shifted = dataclasses.replace(scene, map=dataclasses.replace(scene.map, lanes=moved))
    assert cache.get(shifted).geometry is not first.geometry
    rebuilt = ScoringMap(shifted)
    np.testing.assert_array_equal(cache.get(shifted).centerline_points, rebuilt.centerline_points)
    assert cache.get(scene, dataclasses.replace(MapConfig(), lane_half_width_m=2.0)).geometry is not first.geometry
    assert len(cache._entries) == 2  # least recently used geometry dropped
    with pytest.raises(ValueError):
        first.centerline_points[0, 0, 0] = 1.0  # shared arrays are read-only


def test_cached_and_fresh_maps_score_alike():
    from nuplan_te_planner.scoring import ScoringMapCache

    scene = make_scene(ego_speed_mps=8.0, agents=[AgentSpec(20.0, 0.0, 0.0, 2.0)])
    cache = ScoringMapCache()
    cache.get(scene)
    config = ScorerConfig()
    state = EgoDynamicState(scene.ego.current_pose, 8.0)
    rollout = simulate_tracking(np.stack([profile(8.0), profile(8.0, accel=-3.0)]), state, 40)
    forecasts = constant_velocity_forecasts(scene, 40, DT)
    cached = CandidateScorer(config).score(rollout, forecasts, cache.get(scene))
    fresh = CandidateScorer(config).score(rollout, forecasts, ScoringMap(scene))
    assert cache.hits == 1
    np.testing.assert_array_equal(cached.total, fresh.total)


def test_a_candidate_that_breaks_the_ttc_bound_is_no_yardstick_for_the_progress_of_one_that_yields():
    """A car 11 m ahead at 5 m/s: accelerating from 2 m/s at 2 m/s^2 closes in on it within the TTC bound without
    touching it, braking to a stop keeps the bound. PDM-Closed's rule measures the braking candidate's progress
    against the other's and multiplies it by 0 (below 20% of it); the default measures it against the best candidate
    that keeps the bound: itself."""
    scene = make_scene(ego_speed_mps=2.0, agents=[AgentSpec(11.0, 0.0, 0.0, 5.0)])
    candidates = [profile(2.0, accel=2.0), profile(2.0, accel=-2.0)]
    pdm = score(scene, candidates, config=ScorerConfig(progress_reference="multipliers"))
    ours = score(scene, candidates)
    for result in (pdm, ours):
        assert result.metrics["time_to_collision_within_bound"].tolist() == [0.0, 1.0]
    assert pdm.metrics["no_ego_at_fault_collisions"][0] == 1.0  # the rusher passes the multipliers ...
    assert pdm.metrics["ego_is_making_progress"][1] == 0.0 and pdm.total[1] == 0.0  # ... and sets the yardstick
    assert ours.metrics["ego_progress"][1] == 1.0 and ours.total[1] > ours.total[0]
    with pytest.raises(ValueError, match="progress_reference"):
        ScorerConfig(progress_reference="expert")


def test_comfort_judges_a_rollout_after_the_executed_history_as_nuplan_judges_the_driven_series():
    """The ego has accelerated at +2 m/s^2 for 2 s; a candidate that brakes at -3 m/s^2 from now on is smooth on its
    own, but right after the executed acceleration its longitudinal jerk breaks nuPlan's bound; one that keeps
    accelerating does not."""
    from dataclasses import replace

    from nuplan_te_planner.control import Rollout

    scene = make_scene(ego_speed_mps=8.0)
    t = np.arange(41) * DT
    braking = 8.0 * t - 1.5 * t**2
    keeping = 8.0 * t + 1.0 * t**2
    pose = np.zeros((2, 41, 3))
    pose[0, :, 0], pose[1, :, 0] = braking, keeping
    rollout = Rollout(
        time_s=t,
        pose=pose,
        speed_mps=np.stack([8.0 - 3.0 * t, 8.0 + 2.0 * t]),
        acceleration_mps2=np.stack([np.full(41, -3.0), np.full(41, 2.0)]),
        steering_angle_rad=np.zeros((2, 41)),
        yaw_rate_rps=np.zeros((2, 41)),
        yaw_acceleration_rps2=np.zeros((2, 41)),
    )
    past = scene.ego
    n = len(past.time_s)
    history = replace(past, acceleration_body=np.tile([2.0, 0.0], (n, 1)))
    forecasts = constant_velocity_forecasts(scene, 40, DT)
    scorer = CandidateScorer()
    alone = scorer.score(rollout, forecasts, ScoringMap(scene))
    after = scorer.score(rollout, forecasts, ScoringMap(scene), history=history)
    assert alone.metrics["ego_is_comfortable"].tolist() == [1.0, 1.0]
    assert after.metrics["ego_is_comfortable"].tolist() == [0.0, 1.0]
    no_history = CandidateScorer(ScorerConfig(comfort_history_s=0.0)).score(
        rollout, forecasts, ScoringMap(scene), history=history
    )
    assert no_history.metrics["ego_is_comfortable"].tolist() == [1.0, 1.0]


def test_the_ttc_margin_prefers_the_candidate_that_keeps_it_and_never_leaves_the_planner_without_a_choice():
    """Closing in on a car 20 m ahead (5 m/s) from 10 m/s: braking at 1.0 m/s^2 keeps nuPlan's 0.95 s bound but not
    1.5 s, braking at 1.2 m/s^2 keeps both. With the margin the first loses its TTC score; alone, it keeps it."""
    scene = make_scene(ego_speed_mps=10.0, agents=[AgentSpec(20.0, 0.0, 0.0, 5.0)])
    gentle, firmer = profile(10.0, accel=-1.0), profile(10.0, accel=-1.2)
    margin = ScorerConfig(ttc_margin_s=0.55)
    assert score(scene, [gentle, firmer]).metrics["time_to_collision_within_bound"].tolist() == [1.0, 1.0]
    assert score(scene, [gentle, firmer], config=margin).metrics["time_to_collision_within_bound"].tolist() == [0, 1]
    assert score(scene, [gentle], config=margin).metrics["time_to_collision_within_bound"].tolist() == [1.0]


def test_where_no_candidate_keeps_the_ttc_bound_the_graded_score_prefers_the_later_violation():
    """A standing car beside the lane, 4 m to the right, whose forecast gives it a speed towards the lane: its
    constant-velocity projection reaches the ego's lane, its box never does. From 10 m/s every candidate breaks the
    bound on the way past it (nuPlan's metric: 0 for all); graded, the harder a candidate brakes, the later it breaks
    it and the higher it scores. Where one candidate keeps the bound nuPlan's 0 / 1 stays."""
    graded = ScorerConfig(ttc_graded_when_none_keeps=True)
    candidates = [profile(10.0), profile(10.0, accel=-1.0), profile(10.0, accel=-2.0)]
    scene = make_scene(ego_speed_mps=10.0, agents=[AgentSpec(30.0, -4.0, np.pi / 2, 0.0)])
    forecasts = constant_velocity_forecasts(scene, 40, DT)
    forecasts = dataclasses.replace(forecasts, speed_mps=np.full_like(forecasts.speed_mps, 3.5))
    plain = score(scene, candidates, forecasts)
    assert plain.metrics["no_ego_at_fault_collisions"].tolist() == [1.0, 1.0, 1.0]
    assert plain.metrics["time_to_collision_within_bound"].tolist() == [0.0, 0.0, 0.0]
    ttc = score(scene, candidates, forecasts, config=graded).metrics["time_to_collision_within_bound"]
    assert 0.0 < ttc[0] < ttc[1] < ttc[2] < 1.0
    first_state = np.full(3, 41)
    events = plain.ttc_events
    np.minimum.at(first_state, events[0], events[1])
    np.testing.assert_allclose(ttc, first_state / 41.0)

    farther = make_scene(ego_speed_mps=10.0, agents=[AgentSpec(35.0, -4.0, np.pi / 2, 0.0)])
    forecasts = constant_velocity_forecasts(farther, 40, DT)
    forecasts = dataclasses.replace(forecasts, speed_mps=np.full_like(forecasts.speed_mps, 3.5))
    kept = score(farther, candidates, forecasts, config=graded).metrics["time_to_collision_within_bound"]
    assert kept.tolist() == [0.0, 0.0, 1.0]


def test_comfort_at_the_simulations_first_step_judges_the_rollout_from_its_start_as_nuplan_does():
    """nuPlan's comfort metric filters the driven series from the simulation's first state: the log before it is
    never part of it. A rollout that turns the logged braking (-1.5 m/s^2) into an acceleration at 3 m/s^3 breaks
    the jerk bound at the series' edge when it is driven from the first step (``driven_steps=0``); with the logged
    braking in front of it (any history, or once a few steps are driven) the filters see no edge and it passes."""
    from nuplan_te_planner.control import Rollout

    scene = make_scene(ego_speed_mps=8.0)
    t = np.arange(41) * DT
    acceleration = np.minimum(-1.5 + 3.0 * t, 1.0)
    speed = 8.0 + np.concatenate([[0.0], np.cumsum(acceleration[:-1] * DT)])
    pose = np.zeros((1, 41, 3))
    pose[0, :, 0] = np.concatenate([[0.0], np.cumsum(speed[:-1] * DT)])
    zeros = np.zeros((1, 41))
    rollout = Rollout(t, pose, speed[None], acceleration[None], zeros, zeros, zeros)
    history = dataclasses.replace(scene.ego, acceleration_body=np.tile([-1.5, 0.0], (len(scene.ego.time_s), 1)))
    forecasts = constant_velocity_forecasts(scene, 40, DT)
    scorer = CandidateScorer()

    def comfortable(driven_steps):
        scores = scorer.score(rollout, forecasts, ScoringMap(scene), history=history, driven_steps=driven_steps)
        return float(scores.metrics["ego_is_comfortable"][0])

    assert comfortable(0) == 0.0
    assert comfortable(None) == comfortable(5) == comfortable(15) == 1.0


def test_the_near_path_filter_never_drops_a_point_within_the_radius():
    import shapely

    from nuplan_te_planner.scoring.scene_map import ReferencePath

    t = np.linspace(0.0, 1.0, 7)  # a coarse curved path: segments of ~25 m, far longer than the tree's spacing
    xy = np.stack([150.0 * t, 20.0 * np.sin(3.0 * t)], axis=1)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    path = ReferencePath(xy, arc, np.zeros(7), np.zeros(7, int), np.full(7, np.nan), np.zeros(0))
    points = np.random.default_rng(0).uniform([-20.0, -40.0], [170.0, 50.0], size=(5000, 2))
    distance = shapely.distance(path.line, shapely.points(points))
    points[:3] = [np.nan, 0.0], [np.inf, 1.0], [0.0, np.nan]
    distance[:3] = np.inf
    for radius in (0.5, 3.0, 10.0):
        near = path.may_be_within(points, radius)
        assert bool(near[distance <= radius].all())
        assert not bool(near[:3].any())
        assert near.mean() < 2.0 * (distance <= radius + 1.0).mean()  # and it filters: little beyond the radius
