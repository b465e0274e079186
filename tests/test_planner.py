"""The devkit-free planner step: choices on hand-built scenes and a safe trajectory for bad input."""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
import pytest
import torch

from nuplan_te_planner.model import GameFormer
from nuplan_te_planner.planner import CANDIDATE_SOURCES, PLAN_STAGES, PlannerConfig, TEPlanner
from nuplan_te_planner.scenarios import AgentSpec, RoadSpec, make_scene, traffic_scene
from nuplan_te_planner.scene import AgentsHistory, AgentType, LaneSet, MapContext, Scene, TrafficLightStatus
from nuplan_te_planner.scoring import METRIC_GROUPS, ProposalConfig

RULES = PlannerConfig(candidate_sources=("centerline",), forecast_mode="constant_velocity")


@pytest.fixture(scope="module")
def planner(model) -> TEPlanner:
    return TEPlanner(model)


def assert_safe_trajectory(result, scene):
    trajectory = result.trajectory
    assert trajectory.is_finite()
    assert trajectory.duration_s >= 8.0 - 1e-9
    assert trajectory.time_s[0] == pytest.approx(scene.time_s)
    assert np.allclose(trajectory.pose[0], scene.ego.current_pose)
    assert np.all(np.diff(trajectory.time_s) > 0)


def test_plan_reports_candidates_entropy_and_timings(planner):
    scene = traffic_scene(20, seed=1)
    result = planner.plan(scene)
    assert_safe_trajectory(result, scene)
    report = result.report
    assert set(report.candidate_sources) == set(CANDIDATE_SOURCES)
    assert report.candidate_sources.count("ego_modes") == 6
    assert len(report.scores.total) == len(report.candidate_sources)
    assert report.agent_entropy.shape == (3, len(report.agent_tokens))  # levels 0..2, ego + decoded neighbours
    assert report.agent_tokens[0] == "ego" and len(report.agent_tokens) == 11
    assert report.frozen_after_level.shape == (len(report.agent_tokens),)
    assert report.frozen_after_level[0] == -1  # the ego is never frozen by default
    assert set(report.timings_ms) == set(PLAN_STAGES)
    timings = report.timings_ms
    after_model = sum(timings[k] for k in ("forecasts", "map", "candidates", "rollouts", "metrics"))
    assert 0 < after_model <= timings["scoring"] + 1e-6
    assert sum(timings[k] for k in METRIC_GROUPS) <= timings["metrics"] + 1e-6
    assert timings["features"] + timings["model"] + timings["scoring"] <= timings["total"] + 1e-6
    assert report.decision in ("scored", "emergency_stop", "fallback_stop")


def test_red_light_stops_the_ego(model):
    scene = make_scene(ego_speed_mps=8.0, road=RoadSpec(junction_at_m=30.0, junction_light=TrafficLightStatus.RED))
    result = TEPlanner(model, config=RULES).plan(scene)
    assert result.report.decision == "scored"
    front = result.trajectory.pose[:, 0] + 4.049
    assert front.max() <= 30.0 + 0.5
    assert result.trajectory.speed_mps[-1] < 0.5
    green = make_scene(ego_speed_mps=8.0, road=RoadSpec(junction_at_m=30.0))
    assert TEPlanner(model, config=RULES).plan(green).trajectory.pose[-1, 0] > 60.0


def test_a_candidate_that_rear_ends_the_lead_car_is_not_chosen(model):
    scene = make_scene(ego_speed_mps=10.0, agents=[AgentSpec(26.0, 0.0, 0.0, 0.0)])  # stopped, 26 m ahead
    result = TEPlanner(model, config=RULES).plan(scene)
    scores = result.report.scores
    assert (scores.metrics["no_ego_at_fault_collisions"] == 0.0).sum() >= 3  # the faster proposals brake too late
    assert result.report.decision == "scored"
    assert scores.metrics["no_ego_at_fault_collisions"][result.report.chosen] == 1.0
    assert result.trajectory.pose[:, 0].max() + 4.049 < 26.0 - 2.3


def test_stopping_fallback_when_every_candidate_collides(model):
    """PDM-Closed's grid alone: every proposal reaches the stopped car; the fallback brakes at 4.05 m/s^2. With the
    stopping proposal (the default) that one is scored, wins and stops short of the car as well."""
    scene = make_scene(ego_speed_mps=10.0, agents=[AgentSpec(22.0, 0.0, 0.0, 0.0)])
    grid_only = dataclasses.replace(RULES, proposals=ProposalConfig(stop_deceleration_mps2=None, yield_horizon_s=None))
    result = TEPlanner(model, config=grid_only).plan(scene)
    assert result.report.decision == "fallback_stop"
    assert result.trajectory.speed_mps[-1] == 0.0
    assert result.trajectory.pose[:, 0].max() + 4.049 < 22.0 - 2.3  # braking at 4.05 m/s^2 stops in 12.3 m
    with_stop = TEPlanner(model, config=RULES).plan(scene)
    assert with_stop.report.decision == "scored"
    assert with_stop.report.scores.metrics["no_ego_at_fault_collisions"][with_stop.report.chosen] == 1.0
    assert with_stop.trajectory.pose[:40, 0].max() + 4.049 < 22.0 - 2.3


def test_a_candidate_leaving_the_drivable_area_is_not_chosen(model):
    scene = make_scene(ego_speed_mps=10.0, road=RoadSpec(lanes=1))
    result = TEPlanner(model, config=RULES).plan(scene)
    scores = result.report.scores
    assert (scores.metrics["drivable_area_compliance"] == 0.0).any()  # the +-1 m offsets on a single lane
    assert scores.metrics["drivable_area_compliance"][result.report.chosen] == 1.0


def test_faster_safe_progress_wins_on_an_empty_road(model):
    scene = make_scene(ego_speed_mps=12.0)
    result = TEPlanner(model, config=RULES).plan(scene)
    scores = result.report.scores
    chosen = result.report.chosen
    assert scores.total[chosen] == pytest.approx(scores.total.max())
    assert scores.progress_m[chosen] >= np.sort(scores.progress_m)[-4]  # among the fastest
    assert scores.metrics["ego_progress"][chosen] > 0.99


def test_thresholds_change_at_run_time(model):
    planner = TEPlanner(model, config=dataclasses.replace(PlannerConfig(), thresholds=None))
    scene = traffic_scene(20, seed=2)
    ungated = planner.plan(scene).report.agent_decodes
    planner.set_thresholds((1e9, 1e9))
    frozen = planner.plan(scene).report
    assert frozen.agent_decodes < ungated
    assert (frozen.frozen_after_level[1:] == 0).all()


class RaisingGameFormer(GameFormer):
    def forward(self, inputs):
        raise RuntimeError("simulated model failure")


def _bad_scenes():
    base = make_scene(ego_speed_mps=8.0, agents=[AgentSpec(30.0, 0.0, 0.0, 5.0), AgentSpec(10.0, 3.5, 0.0, 8.0)])
    no_route_lanes = dataclasses.replace(base.map.lanes, on_route=np.zeros(len(base.map.lanes), dtype=bool))
    pose = base.agents.pose.copy()
    pose[-1, 0, 0] = np.nan
    nan_agents = dataclasses.replace(base.agents, pose=pose)
    overlap = make_scene(ego_speed_mps=8.0, agents=[AgentSpec(1.5, 0.0, 0.0, 8.0), AgentSpec(3.0, 0.5, 0.3, 0.0)])
    return {
        "no agents": make_scene(ego_speed_mps=8.0),
        "no route": Scene(
            base.ego, base.agents, MapContext(no_route_lanes, base.map.crosswalks, base.map.drivable_area), ()
        ),
        "no map": Scene(base.ego, base.agents, MapContext(LaneSet.empty()), ()),
        "ego off the map": make_scene(ego_xy=(0.0, 80.0), ego_speed_mps=8.0),
        "agents overlapping the ego": overlap,
        "NaN in an agent's state": Scene(base.ego, nan_agents, base.map, base.route_roadblock_ids),
        "no agents history": Scene(
            base.ego, AgentsHistory.empty(len(base.ego.time_s)), base.map, base.route_roadblock_ids
        ),
    }


@pytest.mark.parametrize("case", list(_bad_scenes()))
def test_bad_input_still_gives_a_safe_trajectory(planner, case):
    scene = _bad_scenes()[case]
    result = planner.plan(scene)
    assert_safe_trajectory(result, scene)


@pytest.mark.parametrize("case", list(_bad_scenes()))
def test_bad_input_with_the_hybrid_output_still_gives_a_safe_trajectory(model, case):
    scene = _bad_scenes()[case]
    result = TEPlanner(model, config=PlannerConfig(hybrid_horizon_s=2.0)).plan(scene)
    assert_safe_trajectory(result, scene)
    assert result.report.hybrid_tail == (result.report.decision == "scored")


def test_hybrid_output_without_the_model_returns_the_winner():
    torch.manual_seed(0)
    result = TEPlanner(RaisingGameFormer().eval(), config=PlannerConfig(hybrid_horizon_s=2.0)).plan(
        make_scene(ego_speed_mps=8.0)
    )
    assert result.report.decision == "scored" and not result.report.hybrid_tail


def test_nan_agent_is_dropped_and_logged(planner, caplog):
    scene = _bad_scenes()["NaN in an agent's state"]
    with caplog.at_level(logging.WARNING, logger="nuplan_te_planner"):
        result = planner.plan(scene)
    assert any("non-finite current state" in r for r in result.report.reasons)
    assert "non-finite current state" in caplog.text


def test_ego_off_the_map_stops_and_says_why(planner):
    result = planner.plan(_bad_scenes()["ego off the map"])
    assert result.report.decision == "fallback_stop"
    assert result.trajectory.speed_mps[-1] == 0.0
    assert result.report.reasons


def test_model_exception_is_logged_and_planning_goes_on(caplog):
    torch.manual_seed(0)
    planner = TEPlanner(RaisingGameFormer().eval())
    scene = make_scene(ego_speed_mps=8.0)
    with caplog.at_level(logging.WARNING, logger="nuplan_te_planner"):
        result = planner.plan(scene)
    assert_safe_trajectory(result, scene)
    assert "simulated model failure" in caplog.text
    assert set(result.report.candidate_sources) == {"centerline"}


def test_model_exception_without_other_candidates_stops():
    planner = TEPlanner(RaisingGameFormer().eval(), config=PlannerConfig(candidate_sources=("ego_modes",)))
    scene = make_scene(ego_speed_mps=8.0)
    result = planner.plan(scene)
    assert_safe_trajectory(result, scene)
    assert result.report.decision == "fallback_stop"
    assert result.trajectory.speed_mps[-1] == 0.0


def test_non_finite_model_output_is_not_used(caplog):
    torch.manual_seed(0)
    model = GameFormer().eval()
    with torch.no_grad():
        for parameter in model.planner.parameters():
            parameter.fill_(float("nan"))
    scene = make_scene(ego_speed_mps=8.0)
    with caplog.at_level(logging.WARNING, logger="nuplan_te_planner"):
        result = TEPlanner(model).plan(scene)
    assert_safe_trajectory(result, scene)
    assert "non-finite" in caplog.text


def test_non_finite_ego_is_a_clear_error(planner):
    scene = make_scene(ego_speed_mps=8.0)
    pose = scene.ego.pose.copy()
    pose[-1, 0] = np.nan
    broken = Scene(dataclasses.replace(scene.ego, pose=pose), scene.agents, scene.map, scene.route_roadblock_ids)
    with pytest.raises(ValueError, match="ego"):
        planner.plan(broken)


def test_static_objects_and_pedestrians_are_scored(model):
    scene = make_scene(
        ego_speed_mps=6.0,
        agents=[
            AgentSpec(20.0, 0.0, 0.0, 0.0, AgentType.STATIC_OBJECT, 0.5, 0.5),
            AgentSpec(12.0, 3.5, 0.0, 1.0, AgentType.PEDESTRIAN, 0.6, 0.6),
        ],
    )
    result = TEPlanner(model, config=RULES).plan(scene)
    assert_safe_trajectory(result, scene)
    assert result.report.scores.metrics["no_ego_at_fault_collisions"][result.report.chosen] == 1.0


def test_config_is_validated():
    with pytest.raises(ValueError, match="candidate_sources"):
        PlannerConfig(candidate_sources=("magic",))
    with pytest.raises(ValueError, match="forecast_mode"):
        PlannerConfig(forecast_mode="psychic")
    with pytest.raises(ValueError, match="8 s"):
        PlannerConfig(trajectory_horizon_s=4.0)
    with pytest.raises(ValueError, match="cannot exceed the model's 8 s"):
        PlannerConfig(trajectory_horizon_s=9.0)
    with pytest.raises(ValueError, match=r"hybrid_horizon_s must lie in \[1, 8\)"):
        PlannerConfig(hybrid_horizon_s=0.5)
    with pytest.raises(ValueError, match="hybrid_horizon_s"):
        PlannerConfig(hybrid_horizon_s=8.0)


def test_without_a_model_the_planner_loads_the_checkpoint_named_or_shipped(tmp_path, monkeypatch, model):
    import torch

    from nuplan_te_planner.model import checkpoint

    monkeypatch.delenv(checkpoint.CHECKPOINT_ENV, raising=False)
    monkeypatch.setattr(checkpoint, "SHIPPED_CHECKPOINT", tmp_path / "shipped.pth")
    with pytest.raises(FileNotFoundError, match="none shipped"):
        TEPlanner()
    torch.save(model.state_dict(), tmp_path / "shipped.pth")
    shipped = TEPlanner()
    assert all(torch.equal(a, b) for a, b in zip(shipped.model.state_dict().values(), model.state_dict().values()))
    assert not torch.equal(next(TEPlanner(checkpoint_path="random").model.parameters()), next(model.parameters()))


def test_emergency_stop_before_an_unavoidable_object_at_low_speed(model):
    # every proposal touches the cone within 2 s (an object collision costs 0.5, so they still score above 0)
    cone = AgentSpec(6.0, 0.0, 0.0, 0.0, AgentType.STATIC_OBJECT, 0.5, 0.5)
    scene = make_scene(ego_speed_mps=4.0, agents=[cone])
    result = TEPlanner(model, config=dataclasses.replace(RULES, stop_for_tracker=True)).plan(scene)
    assert result.report.decision == "emergency_stop"
    assert any("emergency stop" in r for r in result.report.reasons)
    # the reference is built for the tracker: its LQR commands the full braking at once
    from nuplan_te_planner.control import PACIFICA, BicycleConfig, EgoDynamicState, LQRConfig, simulate_tracking

    ego = scene.ego
    state = EgoDynamicState(ego.current_pose, 4.0, 0.0)
    rollout = simulate_tracking(result.trajectory.pose[None], state, 3, LQRConfig(), BicycleConfig(), PACIFICA)
    lag = BicycleConfig().accel_time_constant_s
    assert rollout.acceleration_mps2[0, 1] == pytest.approx(-4.05 * 0.1 / (0.1 + lag), rel=0.01)
    assert result.trajectory.pose[-1, 0] > ego.current_pose[0]  # its far end: at rest ahead of the ego
    assert np.isfinite(result.trajectory.pose).all()
    profile = TEPlanner(model, config=RULES).plan(scene)  # the default: a braking profile
    assert profile.report.decision == "emergency_stop"
    assert profile.trajectory.speed_mps[-1] == 0.0
    assert profile.trajectory.acceleration_mps2[0] == pytest.approx(-4.05)
    faster = make_scene(ego_speed_mps=8.0, agents=[AgentSpec(40.0, 0.0, 0.0, 0.0, AgentType.STATIC_OBJECT, 0.5, 0.5)])
    assert TEPlanner(model, config=RULES).plan(faster).report.decision == "scored"


def _driven_stop(make_trajectory, speed_mps: float, steps: int = 40):
    """The ego's speeds [m/s] and distance [m] when it replans a stop every 0.1 s and the tracker follows it."""
    from nuplan_te_planner.control import PACIFICA, BicycleConfig, EgoDynamicState, LQRConfig, simulate_tracking

    state = EgoDynamicState(np.zeros(3), speed_mps, 0.0)
    speeds = [speed_mps]
    for _ in range(steps):
        trajectory = make_trajectory(state, np.arange(81) * 0.1)
        rollout = simulate_tracking(trajectory.pose[None], state, 1, LQRConfig(), BicycleConfig(), PACIFICA)
        speed, acceleration = float(rollout.speed_mps[0, 1]), float(rollout.acceleration_mps2[0, 1])
        state = EgoDynamicState(rollout.pose[0, 1], speed, acceleration)
        speeds.append(state.speed_mps)
    return np.array(speeds), float(state.pose[0])


@pytest.mark.parametrize("speed_mps", [4.0, 2.0, 0.5])
def test_the_tracked_stop_brakes_hard_and_holds_the_ego_where_a_braking_profile_creeps_on(speed_mps):
    from nuplan_te_planner.control import LQRConfig
    from nuplan_te_planner.planner import straight_stop, tracked_stop

    tracked, tracked_m = _driven_stop(lambda state, t: tracked_stop(state, t, 4.05, LQRConfig()), speed_mps)
    profile, profile_m = _driven_stop(
        lambda state, t: straight_stop(state.pose, max(state.speed_mps, 0.0), t, 4.05), speed_mps
    )
    assert tracked_m < 0.75 * profile_m  # the profile's LQR braking is only about 0.9 v per second
    assert abs(tracked[20]) < 0.05 and abs(tracked[-1]) < 0.01  # stopped within 2 s, and held
    assert tracked.min() > -0.02  # never rolls backwards
    assert profile[20] > 0.1 * speed_mps  # the profile is still moving after 2 s


def test_hybrid_output_is_the_winner_then_the_planner_heads_plan(model):
    scene = traffic_scene(8, seed=2)
    plain = TEPlanner(model).plan(scene)
    hybrid = TEPlanner(model, config=PlannerConfig(hybrid_horizon_s=2.0)).plan(scene)
    assert plain.report.decision == hybrid.report.decision == "scored"
    assert hybrid.report.hybrid_tail and not plain.report.hybrid_tail
    assert plain.report.candidate_sources[plain.report.chosen] != "planner_plan"  # else both parts are the plan
    assert_safe_trajectory(hybrid, scene)
    head = slice(0, 21)  # 0 .. 2 s: the scored winner, sample for sample
    for name in ("pose", "speed_mps", "acceleration_mps2", "yaw_rate_rps"):
        np.testing.assert_array_equal(getattr(hybrid.trajectory, name)[head], getattr(plain.trajectory, name)[head])
    plan_pose = hybrid.report.candidate_poses[hybrid.report.candidate_sources.index("planner_plan")]
    np.testing.assert_array_equal(hybrid.trajectory.pose[21:], plan_pose[21:])  # 2.1 .. 8 s: the planner head's plan
    assert not np.allclose(hybrid.trajectory.pose[21:], plain.trajectory.pose[21:])


def test_hybrid_output_never_splits_a_stop(model):
    cone = AgentSpec(6.0, 0.0, 0.0, 0.0, AgentType.STATIC_OBJECT, 0.5, 0.5)
    scene = make_scene(ego_speed_mps=4.0, agents=[cone])
    for stop_for_tracker in (False, True):
        rules = dataclasses.replace(RULES, stop_for_tracker=stop_for_tracker)
        result = TEPlanner(model, config=dataclasses.replace(rules, hybrid_horizon_s=2.0)).plan(scene)
        assert result.report.decision == "emergency_stop" and not result.report.hybrid_tail
        alone = TEPlanner(model, config=rules).plan(scene).trajectory  # the same stop throughout
        np.testing.assert_array_equal(result.trajectory.pose, alone.pose)
        np.testing.assert_array_equal(result.trajectory.speed_mps, alone.speed_mps)


@pytest.mark.parametrize("forecast_mode", ["weighted", "hedged"])
def test_every_forecast_mode_plans_a_safe_trajectory_and_reports_its_forecasts(model, forecast_mode):
    scene = traffic_scene(20, seed=1)
    result = TEPlanner(model, config=PlannerConfig(forecast_mode=forecast_mode)).plan(scene)
    assert_safe_trajectory(result, scene)
    modes = {"weighted": 6, "hedged": 2}[forecast_mode]
    assert result.report.forecast_pose.shape[1] == modes


def test_an_agent_overlapping_the_ego_now_is_ignored_as_nuplan_does(model):
    """nuPlan counts a track's collision once, from its first overlap: an agent the ego already overlaps (noisy
    tracked boxes do) is no collision for any candidate, so the ego drives on along the free lane."""
    scene = make_scene(ego_speed_mps=8.0, agents=[AgentSpec(3.0, 0.5, 0.3, 0.0)])  # standing, on the ego's bumper
    result = TEPlanner(model, config=RULES).plan(scene)
    assert_safe_trajectory(result, scene)
    assert result.report.decision == "scored", result.report.reasons
    assert result.trajectory.pose[-1, 0] - scene.ego.current_pose[0] > 30.0


def _plan_summary(result):
    report = result.report
    return report.decision, report.chosen, result.trajectory.pose, report.agent_entropy


def test_the_model_stage_makes_no_tensor_off_the_configured_device():
    """The ``device: cuda`` code path, checked on a CPU: with torch's default device set to ``meta``, a tensor that
    the features, the model or the planner made without the configured device would be a meta tensor, which fails
    (or gives garbage values) when it meets the real ones; so the plan must equal the one under the usual default."""
    from nuplan_te_planner.model.checkpoint import SHIPPED_CHECKPOINT

    scene = traffic_scene(20, seed=3)
    planner = TEPlanner(checkpoint_path=str(SHIPPED_CHECKPOINT), config=PlannerConfig(device="cpu"))
    reference = _plan_summary(planner.plan(scene))
    torch.set_default_device("meta")
    try:
        result = planner.plan(scene)
    finally:
        torch.set_default_device("cpu")
    assert not result.report.reasons  # in particular no "model failed"
    got = _plan_summary(result)
    assert got[:2] == reference[:2]
    np.testing.assert_array_equal(got[2], reference[2])
    np.testing.assert_array_equal(got[3], reference[3])


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device: the CUDA run is checked where one is")
def test_the_planner_on_cuda_plans_as_on_the_cpu():
    from nuplan_te_planner.model.checkpoint import SHIPPED_CHECKPOINT

    scene = traffic_scene(20, seed=3)
    results = [
        TEPlanner(checkpoint_path=str(SHIPPED_CHECKPOINT), config=PlannerConfig(device=device)).plan(scene)
        for device in ("cpu", "cuda")
    ]
    assert all(r.report.decision == "scored" and not r.report.reasons for r in results)
    assert results[0].report.chosen == results[1].report.chosen
    np.testing.assert_allclose(results[1].trajectory.pose, results[0].trajectory.pose, atol=1e-3)
