"""nuPlan's LQR tracker + kinematic bicycle, batched over candidates."""

from __future__ import annotations

import numpy as np
import pytest

from nuplan_te_planner.control import PACIFICA, EgoDynamicState, fit_velocity_curvature_profiles, simulate_tracking


def arc(speed_mps: float, curvature: float, steps: int = 81, dt: float = 0.1, start=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Rear-axle poses along a constant-curvature arc driven at constant speed."""
    s = speed_mps * np.arange(steps) * dt
    heading = start[2] + curvature * s
    ds = np.diff(s)
    x = start[0] + np.concatenate([[0.0], np.cumsum(np.cos(heading[:-1]) * ds)])
    y = start[1] + np.concatenate([[0.0], np.cumsum(np.sin(heading[:-1]) * ds)])
    return np.stack([x, y, heading], axis=1)


def start_of(reference: np.ndarray, speed: float, curvature: float) -> EgoDynamicState:
    return EgoDynamicState(
        reference[0], speed, 0.0, float(np.arctan(PACIFICA.wheel_base_m * curvature)), speed * curvature
    )


def test_straight_feasible_trajectory_is_tracked_exactly():
    reference = arc(10.0, 0.0, start=(5.0, -3.0, 0.4))
    rollout = simulate_tracking(reference[None], start_of(reference, 10.0, 0.0), 40)
    error = np.hypot(*(rollout.pose[0, :, :2] - reference[:41, :2]).T)
    assert error.max() < 1e-6
    assert np.allclose(rollout.speed_mps, 10.0, atol=1e-6)


@pytest.mark.parametrize("speed, curvature", [(10.0, 0.01), (15.0, 0.02), (5.0, 0.05)])
def test_constant_curvature_arcs_are_tracked_within_two_centimetres(speed, curvature):
    reference = arc(speed, curvature)
    rollout = simulate_tracking(reference[None], start_of(reference, speed, curvature), 40)
    assert np.hypot(*(rollout.pose[0, :, :2] - reference[:41, :2]).T).max() < 0.02


def test_initial_lateral_offset_decays():
    reference = arc(10.0, 0.0)
    state = EgoDynamicState(reference[0] + np.array([0.0, 0.5, 0.0]), 10.0)
    rollout = simulate_tracking(reference[None], state, 40)
    lateral = np.abs(rollout.pose[0, :, 1])
    assert lateral[-1] < 0.1 < lateral[0]


def test_stopping_reference_brings_the_ego_to_rest():
    reference = np.repeat(arc(0.0, 0.0)[:1], 81, axis=0)
    rollout = simulate_tracking(reference[None], EgoDynamicState(reference[0], 0.15), 40)
    assert rollout.speed_mps[0, -1] < 0.05
    assert np.all(np.abs(rollout.steering_angle_rad) < 1e-12)


def test_batched_rollout_equals_one_by_one():
    references = np.stack([arc(8.0, 0.0), arc(12.0, 0.02), arc(3.0, -0.05)])
    state = EgoDynamicState(np.array([0.2, -0.1, 0.05]), 9.0, 0.3, 0.01, 0.0)
    batched = simulate_tracking(references, state, 40)
    for i in range(3):
        single = simulate_tracking(references[i : i + 1], state, 40)
        assert np.allclose(batched.pose[i], single.pose[0], atol=1e-12)
        assert np.allclose(batched.speed_mps[i], single.speed_mps[0], atol=1e-12)


def test_velocity_fit_recovers_speed_and_acceleration():
    t = np.arange(81) * 0.1
    s = 5.0 * t + 0.5 * 1.0 * t**2
    reference = np.stack([s, np.zeros_like(s), np.zeros_like(s)], axis=1)
    velocity, acceleration, curvature, _ = fit_velocity_curvature_profiles(reference[None])
    assert velocity[0, 0] == pytest.approx(5.05, abs=0.02)  # mean speed over the first step
    assert np.allclose(acceleration[0, 5:-5], 1.0, atol=0.02)
    assert np.allclose(curvature, 0.0, atol=1e-9)


def test_bad_reference_shape_is_refused():
    with pytest.raises(ValueError, match="reference poses"):
        fit_velocity_curvature_profiles(np.zeros((2, 3, 3)))
