"""Against nuplan-devkit's own LQRTracker and KinematicBicycleModel (skips where the devkit is not installed)."""

from __future__ import annotations

import numpy as np
import pytest

nuplan = pytest.importorskip(
    "nuplan.planning.simulation.controller.tracker.lqr", reason="nuplan-devkit is not installed"
)

from nuplan.common.actor_state.ego_state import EgoState  # noqa: E402
from nuplan.common.actor_state.state_representation import StateSE2, StateVector2D, TimePoint  # noqa: E402
from nuplan.common.actor_state.vehicle_parameters import get_pacifica_parameters  # noqa: E402
from nuplan.planning.simulation.controller.motion_model.kinematic_bicycle import KinematicBicycleModel  # noqa: E402
from nuplan.planning.simulation.simulation_time_controller.simulation_iteration import SimulationIteration  # noqa: E402
from nuplan.planning.simulation.trajectory.interpolated_trajectory import InterpolatedTrajectory  # noqa: E402

from nuplan_te_planner.control import PACIFICA, EgoDynamicState, LQRConfig, simulate_tracking  # noqa: E402


@pytest.mark.parametrize("speed, accel, curvature", [(8.0, 0.5, 0.0), (0.1, 1.0, 0.02), (12.0, -2.0, -0.01)])
def test_rollout_matches_the_devkit_step_by_step(speed, accel, curvature):
    vehicle = get_pacifica_parameters()
    assert vehicle.wheel_base == PACIFICA.wheel_base_m and vehicle.rear_axle_to_center == pytest.approx(
        PACIFICA.rear_axle_to_center_m
    )
    cfg = LQRConfig()
    tracker = nuplan.LQRTracker(
        q_longitudinal=[cfg.q_longitudinal],
        r_longitudinal=[cfg.r_longitudinal],
        q_lateral=list(cfg.q_lateral),
        r_lateral=[cfg.r_lateral],
        discretization_time=cfg.discretization_time_s,
        tracking_horizon=cfg.tracking_horizon,
        jerk_penalty=cfg.jerk_penalty,
        curvature_rate_penalty=cfg.curvature_rate_penalty,
        stopping_proportional_gain=cfg.stopping_proportional_gain,
        stopping_velocity=cfg.stopping_velocity_mps,
        vehicle=vehicle,
    )
    model = KinematicBicycleModel(vehicle)
    t = np.arange(81) * 0.1
    s = np.maximum.accumulate(np.maximum(speed * t + 0.5 * accel * t**2, 0.0))
    heading = 0.3 + curvature * s
    ds = np.diff(s, prepend=0.0)
    poses = np.stack([100 + np.cumsum(np.cos(heading) * ds), -50 + np.cumsum(np.sin(heading) * ds), heading], 1)
    trajectory = InterpolatedTrajectory(
        [
            EgoState.build_from_rear_axle(
                StateSE2(*p),
                StateVector2D(max(speed + accel * ti, 0.0), 0.0),
                StateVector2D(accel, 0.0),
                0.0,
                TimePoint(int(round(ti * 1e6))),
                vehicle,
            )
            for p, ti in zip(poses, t)
        ]
    )
    start = EgoDynamicState(poses[0] + np.array([0.3, -0.2, 0.02]), speed + 0.5, 0.2, 0.01, 0.0)
    ego = EgoState.build_from_rear_axle(
        StateSE2(*start.pose),
        StateVector2D(start.speed_mps, 0.0),
        StateVector2D(start.acceleration_mps2, 0.0),
        start.steering_angle_rad,
        TimePoint(0),
        vehicle,
        angular_vel=start.yaw_rate_rps,
    )
    devkit = []
    for i in range(40):
        now, nxt = (
            SimulationIteration(TimePoint(i * 100000), i),
            SimulationIteration(TimePoint((i + 1) * 100000), i + 1),
        )
        ego = model.propagate_state(
            ego, tracker.track_trajectory(now, nxt, ego, trajectory), nxt.time_point - now.time_point
        )
        devkit.append(
            [
                ego.rear_axle.x,
                ego.rear_axle.y,
                ego.rear_axle.heading,
                ego.dynamic_car_state.rear_axle_velocity_2d.x,
                ego.tire_steering_angle,
            ]
        )
    ours = simulate_tracking(poses[None], start, 40)
    mine = np.stack(
        [
            ours.pose[0, 1:, 0],
            ours.pose[0, 1:, 1],
            ours.pose[0, 1:, 2],
            ours.speed_mps[0, 1:],
            ours.steering_angle_rad[0, 1:],
        ],
        1,
    )
    assert np.abs(mine - np.array(devkit)).max() < 1e-8
