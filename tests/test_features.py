"""Scene -> GameFormer-Planner inputs: frames, selection rules, resampling, padding, batching."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from nuplan_te_planner.features import EgoFeature, FeatureBuilder, LaneFeature, NeighborFeature, collate
from nuplan_te_planner.features.gameformer import resample_polylines, savgol_yaw_rate
from nuplan_te_planner.scene import (
    AgentsHistory,
    AgentType,
    EgoHistory,
    LaneSet,
    MapContext,
    PolylineSet,
    Scene,
    TrafficLightStatus,
)

STEPS = 21
HEADING = math.pi / 2  # the ego drives north


def ego_history(steps: int = STEPS) -> EgoHistory:
    t = np.arange(steps) * 0.1
    y = 5.0 * t  # 5 m/s north from (300, 400)
    pose = np.stack([np.full(steps, 300.0), 400.0 + y, np.full(steps, HEADING)], axis=1)
    return EgoHistory(t, pose, np.tile([5.0, 0.0], (steps, 1)), np.tile([0.3, 0.0], (steps, 1)))


def agents(specs, steps: int = STEPS) -> AgentsHistory:
    """specs: list of (token, type, (x, y, heading) now in the global frame, global velocity)."""
    a = len(specs)
    pose = np.zeros((steps, a, 3))
    velocity = np.zeros((steps, a, 2))
    for i, (_, _, now, vel) in enumerate(specs):
        back = (np.arange(steps) - (steps - 1)) * 0.1
        pose[:, i, 0] = now[0] + vel[0] * back
        pose[:, i, 1] = now[1] + vel[1] * back
        pose[:, i, 2] = now[2]
        velocity[:, i] = vel
    return AgentsHistory(
        tuple(s[0] for s in specs),
        [s[1] for s in specs],
        np.ones((steps, a), bool),
        pose,
        velocity,
        np.tile([4.5, 1.9], (steps, a, 1)),
    )


def scene(agent_specs=(), lanes=None, crosswalks=None, steps=STEPS) -> Scene:
    return Scene(
        ego_history(steps),
        agents(list(agent_specs), steps) if agent_specs else AgentsHistory.empty(steps),
        MapContext(lanes=lanes or LaneSet.empty(), crosswalks=crosswalks or PolylineSet.empty()),
    )


def ego_now():
    return np.array([300.0, 410.0])  # where ego_history() ends


def test_ego_history_is_in_the_current_rear_axle_frame():
    ego = FeatureBuilder().build(scene()).arrays["ego_agent_past"]
    assert ego.shape == (21, 7) and ego.dtype == np.float32
    np.testing.assert_allclose(ego[-1, :3], 0.0, atol=1e-6)
    # 2 s ago the ego was 10 m behind itself, straight back along its heading
    np.testing.assert_allclose(ego[0, [EgoFeature.X, EgoFeature.Y, EgoFeature.HEADING]], [-10.0, 0.0, 0.0], atol=1e-5)
    np.testing.assert_allclose(ego[:, EgoFeature.VX : EgoFeature.AY + 1], np.tile([5.0, 0.0, 0.3, 0.0], (21, 1)))


def test_neighbours_are_in_the_ego_frame_sorted_by_distance_and_typed():
    x0, y0 = ego_now()
    specs = [
        ("far", AgentType.VEHICLE, (x0, y0 + 30, HEADING), (0.0, 8.0)),  # 30 m ahead, driving with us
        ("left", AgentType.PEDESTRIAN, (x0 - 5, y0, 0.0), (1.0, 0.0)),  # 5 m to the left, walking east
        ("bike", AgentType.BICYCLE, (x0 + 2, y0 + 10, math.pi), (0.0, 0.0)),
        ("cone", AgentType.STATIC_OBJECT, (x0, y0 + 1, 0.0), (0.0, 0.0)),  # not a GameFormer agent
    ]
    f = FeatureBuilder().build(scene(specs))
    n = f.arrays["neighbor_agents_past"]
    assert f.neighbor_tokens == ("left", "bike", "far")
    assert f.neighbor_index[:4].tolist() == [1, 2, 0, -1]
    now = n[:3, -1]
    np.testing.assert_allclose(now[0, :5], [0.0, 5.0, -HEADING, 0.0, -1.0], atol=1e-5)
    np.testing.assert_allclose(now[1, :3], [10.0, -2.0, math.pi / 2], atol=1e-5)
    np.testing.assert_allclose(now[2, :5], [30.0, 0.0, 0.0, 8.0, 0.0], atol=1e-5)
    np.testing.assert_allclose(now[:, NeighborFeature.LENGTH : NeighborFeature.WIDTH + 1], [[4.5, 1.9]] * 3, atol=1e-6)
    np.testing.assert_array_equal(now[:, NeighborFeature.VEHICLE :], [[0, 1, 0], [0, 0, 1], [1, 0, 0]])
    assert not n[3:].any()  # padding rows are all zero


def test_agents_more_than_6m_behind_are_skipped_among_the_20_nearest():
    x0, y0 = ego_now()
    behind = [(f"b{i}", AgentType.VEHICLE, (x0 + 0.1 * i, y0 - 6.5 - 0.1 * i, HEADING), (0, 0)) for i in range(5)]
    ahead = [(f"a{i}", AgentType.VEHICLE, (x0 + 3.5, y0 + 5.0 + 2.0 * i, HEADING), (0, 0)) for i in range(20)]
    f = FeatureBuilder().build(scene(behind + ahead + [("edge", AgentType.VEHICLE, (x0, y0 - 5.9, HEADING), (0, 0))]))
    # the 20 nearest are the 6 behind-ish ones and 14 ahead; the 5 beyond 6 m behind are dropped, not replaced
    assert f.neighbor_tokens == ("edge",) + tuple(f"a{i}" for i in range(14))


def test_missing_past_steps_take_the_next_observed_state():
    x0, y0 = ego_now()
    history = agents([("late", AgentType.VEHICLE, (x0 + 3, y0 + 10, HEADING), (0.0, 10.0))])
    observed = history.observed.copy()
    observed[:8, 0] = False  # first seen 1.3 s ago
    pose = history.pose.copy()
    pose[:8] = np.nan
    late = AgentsHistory(history.track_tokens, history.agent_type, observed, pose, history.velocity, history.size)
    s = Scene(ego_history(), late)
    n = FeatureBuilder().build(s).arrays["neighbor_agents_past"][0]
    np.testing.assert_allclose(n[:9, :2], np.tile(n[8, :2], (9, 1)))
    assert np.isfinite(n).all() and not np.allclose(n[8, :2], n[9, :2])


def test_yaw_rate_follows_the_devkit_filter():
    heading = np.cumsum(np.full(STEPS, 0.02))[:, None] + 3.1  # crosses +pi, 0.2 rad/s
    rate = savgol_yaw_rate(np.arctan2(np.sin(heading), np.cos(heading)), np.arange(STEPS) * 0.1)
    np.testing.assert_allclose(rate[1:-1, 0], 0.2, atol=1e-9)  # unwrapped, central difference / dt
    np.testing.assert_allclose(rate[[0, -1], 0], 0.02, atol=1e-9)  # the devkit's end points: plain differences


def test_resampling_equals_torch_linear_interpolation_with_aligned_corners():
    rng = np.random.default_rng(0)
    lines = [rng.normal(size=(n, 2)) * 10 for n in (2, 7, 50, 113)]
    ours = resample_polylines(PolylineSet.from_arrays(lines), 50)
    for line, got in zip(lines, ours):
        t = torch.from_numpy(line.T[None])
        want = torch.nn.functional.interpolate(t, 50, mode="linear", align_corners=True)[0].T.numpy()
        np.testing.assert_allclose(got, want, atol=1e-9)
    single = resample_polylines(PolylineSet.from_arrays([np.array([[1.0, 2.0]])]), 5)
    np.testing.assert_allclose(single[0], np.tile([1.0, 2.0], (5, 1)))


def lane_set():
    x0, y0 = ego_now()
    lines = [
        np.stack([np.full(11, x0 + 3.5), y0 - 20 + 10 * np.arange(11)], 1),  # right lane, 3.5 m away
        np.stack([np.full(11, x0), y0 - 20 + 10 * np.arange(11)], 1),  # our lane
        np.stack([np.full(3, x0 - 40), y0 + np.arange(3)], 1),  # far, a connector with a yellow light
        np.stack([x0 + 10 * np.arange(4), np.full(4, y0 + 50.0)], 1),  # a red connector across the road ahead
    ]
    return LaneSet(
        ("right", "ego", "far", "cross"),
        PolylineSet.from_arrays(lines),
        [TrafficLightStatus.UNKNOWN, TrafficLightStatus.UNKNOWN, TrafficLightStatus.YELLOW, TrafficLightStatus.RED],
        [False, True, False, True],
        [False, False, True, True],
        [13.0, 13.0, 10.0, 10.0],
        ("rb1", "rb0", "c2", "c3"),
    )


def test_lanes_nearest_first_with_headings_and_traffic_lights():
    f = FeatureBuilder().build(scene(lanes=lane_set())).arrays
    lanes = f["map_lanes"]
    # nearest point first: ego lane (0 m), right lane (3.5 m), the red connector (~50 m) and the far one (40 m)
    np.testing.assert_allclose(lanes[0, [0, -1], :2], [[-20.0, 0.0], [80.0, 0.0]], atol=1e-4)
    np.testing.assert_allclose(lanes[1, 0, :2], [-20.0, -3.5], atol=1e-4)
    np.testing.assert_allclose(lanes[:2, :, LaneFeature.HEADING], 0.0, atol=1e-6)
    assert np.argmax(lanes[0, 0, LaneFeature.GREEN :]) == 3  # no light: unknown
    np.testing.assert_array_equal(lanes[2, :, LaneFeature.GREEN :], np.tile([0, 0, 0, 1], (50, 1)))  # yellow -> unknown
    np.testing.assert_array_equal(lanes[3, :, LaneFeature.GREEN :], np.tile([0, 0, 1, 0], (50, 1)))  # red
    np.testing.assert_allclose(lanes[3, :, LaneFeature.HEADING], -math.pi / 2, atol=1e-6)
    assert not lanes[4:].any()
    # route lanes are the on-route ones; GameFormer-Planner's yellow quirk can be switched off
    np.testing.assert_allclose(f["route_lanes"][0, 0, :2], [-20.0, 0.0], atol=1e-4)
    assert f["route_lanes"][1].any() and not f["route_lanes"][2:].any()
    from nuplan_te_planner.features import FeatureConfig

    yellow = FeatureBuilder(FeatureConfig(yellow_as_unknown=False)).build(scene(lanes=lane_set())).arrays
    np.testing.assert_array_equal(yellow["map_lanes"][2, 0, LaneFeature.GREEN :], [0, 1, 0, 0])


def test_crosswalks_caps_and_batching():
    x0, y0 = ego_now()
    rings = [
        np.array([[x0 - 5, y0 + d], [x0 + 5, y0 + d], [x0 + 5, y0 + d + 3], [x0 - 5, y0 + d + 3]])
        for d in (12, 6, 30, 18, 24, 40, 50)
    ]
    s = scene(crosswalks=PolylineSet.from_arrays(rings))
    f = FeatureBuilder().build(s)
    cw = f.arrays["map_crosswalks"]
    assert cw.shape == (5, 30, 3) and cw[:, :, :2].any(axis=(1, 2)).all()
    np.testing.assert_allclose(cw[:, 0, 0], [6.0, 12.0, 18.0, 24.0, 30.0], atol=1e-4)  # the 5 nearest, nearest first
    batch = collate([f, FeatureBuilder().build(scene())])
    assert batch["map_crosswalks"].shape == (2, 5, 30, 3) and not batch["map_crosswalks"][1].any()
    assert all(v.dtype == torch.float32 for v in batch.values())


def test_short_history_and_empty_scene_still_give_full_size_inputs():
    f = FeatureBuilder().build(scene(steps=4))
    for name, shape in {
        "ego_agent_past": (21, 7),
        "neighbor_agents_past": (20, 21, 11),
        "map_lanes": (40, 50, 7),
        "map_crosswalks": (5, 30, 3),
        "route_lanes": (10, 50, 3),
    }.items():
        assert f.arrays[name].shape == shape and np.isfinite(f.arrays[name]).all()
    np.testing.assert_allclose(f.arrays["ego_agent_past"][:18, 0], f.arrays["ego_agent_past"][0, 0])


def test_bad_scene_data_is_refused_with_a_clear_error():
    with pytest.raises(ValueError, match="timestamps must increase"):
        EgoHistory(np.zeros(3), np.zeros((3, 3)), np.zeros((3, 2)), np.zeros((3, 2)))
    with pytest.raises(ValueError, match="agents have 5 steps, the ego has 21"):
        Scene(ego_history(), AgentsHistory.empty(5))
    with pytest.raises(ValueError, match="unique"):
        AgentsHistory(
            ("a", "a"), [0, 0], np.ones((1, 2), bool), np.zeros((1, 2, 3)), np.zeros((1, 2, 2)), np.zeros((1, 2, 2))
        )


def test_a_lane_and_an_agent_pointing_straight_back_keep_their_heading_under_rounding_noise():
    """Oncoming lanes and traffic are headed straight back in the ego frame; rounding noise of the order of UTM
    coordinates' (1e-9 m) must not flip their heading feature between -pi and pi (a 2 pi jump of the input)."""

    def features(noise_m: float):
        oncoming = PolylineSet.from_arrays([[[297.0, 460.0], [297.0 - noise_m, 400.0]]])  # southwards
        lanes = LaneSet(("oncoming",), oncoming, [3], [False], [False], [np.nan], ("rb",))
        spec = [("car", AgentType.VEHICLE, (296.5, 430.0, -HEADING + noise_m), (0.0, -5.0))]
        return FeatureBuilder().build(scene(agent_specs=spec, lanes=lanes)).arrays

    exact, left, right = features(0.0), features(1e-9), features(-1e-9)
    for noisy in (left, right):
        np.testing.assert_allclose(
            noisy["map_lanes"][0, :, LaneFeature.HEADING], exact["map_lanes"][0, :, LaneFeature.HEADING], atol=1e-6
        )
        np.testing.assert_allclose(
            noisy["neighbor_agents_past"][0, :, NeighborFeature.HEADING],
            exact["neighbor_agents_past"][0, :, NeighborFeature.HEADING],
            atol=1e-6,
        )
    assert abs(abs(exact["map_lanes"][0, 0, LaneFeature.HEADING]) - math.pi) < 1e-6
