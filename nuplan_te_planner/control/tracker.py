"""nuPlan's two-stage ego controller (LQR tracker + kinematic bicycle), vectorised over candidate trajectories.

This reproduces ``nuplan/planning/simulation/controller/tracker/lqr.py``, ``tracker_utils.py`` and
``motion_model/kinematic_bicycle.py`` for the case the scorer needs: ``C`` candidate reference trajectories, each
sampled at the tracker's discretisation time from the current time on, tracked for ``H`` steps as if the planner
returned the same trajectory at every step (what nuPlan's tracker does when the plan does not change).

Per step and candidate, as nuPlan:

* The reference velocity and curvature profiles come from the two regularised least-squares fits over the whole
  reference (jerk penalty 1e-4, curvature-rate penalty 1e-2). Both fits are batched: the velocity fit's normal matrix
  does not depend on the headings (each row block is a unit vector times a constant row), so it is factorised once;
  the curvature fit's normal matrix is ``L^T diag(v^2) L`` with the same ``L`` and is solved per candidate.
* Longitudinal LQR on the velocity ``tracking_horizon`` steps ahead, lateral LQR on (lateral error, heading error,
  steering angle) over the linear time-varying model, whose ``tracking_horizon``-step transition is evaluated in
  closed form (the per-step matrices are unit upper triangular). Below ``stopping_velocity`` with a stopping reference,
  the proportional stopping controller.
* The kinematic bicycle with first-order lags on acceleration (0.2 s) and steering angle (0.05 s), steering clipped
  to +-pi/3, Euler integration at the rear axle.

All quantities are SI: metres, seconds, radians; poses are rear-axle (x, y, heading) in the global frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Tuple

import numpy as np

from nuplan_te_planner.angles import principal_value
from nuplan_te_planner.arrays import clamp, single_threaded_blas
from nuplan_te_planner.control.vehicle import PACIFICA, VehicleParameters


@dataclass(frozen=True)
class LQRConfig:
    """nuPlan's ``lqr_tracker.yaml``."""

    q_longitudinal: float = 10.0
    r_longitudinal: float = 1.0
    q_lateral: Tuple[float, float, float] = (1.0, 10.0, 0.0)
    r_lateral: float = 1.0
    discretization_time_s: float = 0.1
    tracking_horizon: int = 10
    jerk_penalty: float = 1e-4
    curvature_rate_penalty: float = 1e-2
    stopping_proportional_gain: float = 0.5
    stopping_velocity_mps: float = 0.2

    def __post_init__(self) -> None:
        if self.tracking_horizon < 2:
            raise ValueError("tracking_horizon must be at least 2 (nuPlan's LQR needs it)")
        if not (self.discretization_time_s > 0 and self.jerk_penalty > 0 and self.curvature_rate_penalty > 0):
            raise ValueError("discretization time and both penalties must be positive")


@dataclass(frozen=True)
class BicycleConfig:
    """nuPlan's ``KinematicBicycleModel`` defaults."""

    max_steering_angle_rad: float = np.pi / 3
    accel_time_constant_s: float = 0.2
    steering_angle_time_constant_s: float = 0.05


@dataclass(frozen=True)
class EgoDynamicState:
    """The ego's current state as the controller sees it (rear axle, global frame).

    :param pose: ``(3,)`` x [m], y [m], heading [rad].
    :param speed_mps: longitudinal rear-axle velocity [m/s].
    :param acceleration_mps2: longitudinal rear-axle acceleration [m/s^2].
    :param steering_angle_rad: front tyre steering angle [rad].
    :param yaw_rate_rps: yaw rate [rad/s].
    """

    pose: np.ndarray
    speed_mps: float
    acceleration_mps2: float = 0.0
    steering_angle_rad: float = 0.0
    yaw_rate_rps: float = 0.0


@dataclass(frozen=True)
class Rollout:
    """States the ego would drive, ``C`` candidates x ``H + 1`` steps (index 0 is the current state).

    :param time_s: ``(H + 1,)`` time since now [s].
    :param pose: ``(C, H + 1, 3)`` rear-axle pose, global frame.
    :param speed_mps: ``(C, H + 1)`` longitudinal rear-axle velocity.
    :param acceleration_mps2: ``(C, H + 1)`` longitudinal rear-axle acceleration (after the actuator lag).
    :param steering_angle_rad: ``(C, H + 1)``.
    :param yaw_rate_rps: ``(C, H + 1)`` angular velocity.
    :param yaw_acceleration_rps2: ``(C, H + 1)`` angular acceleration.
    """

    time_s: np.ndarray
    pose: np.ndarray
    speed_mps: np.ndarray
    acceleration_mps2: np.ndarray
    steering_angle_rad: np.ndarray
    yaw_rate_rps: np.ndarray
    yaw_acceleration_rps2: np.ndarray


@lru_cache(maxsize=8)
def _fit_matrices(num_displacements: int, dt: float, jerk_penalty: float) -> Tuple[np.ndarray, np.ndarray]:
    """``L`` (rows a_k of nuPlan's design matrices) and the velocity fit's solution operator ``K`` with x = K s."""
    m = num_displacements
    lower = np.tri(m, dtype=np.float64) * dt**2  # row k: dt^2 in columns 1..k
    lower[:, 0] = dt
    jerk = np.zeros((max(m - 2, 0), m))
    if m > 2:
        idx = np.arange(m - 2)
        jerk[idx, idx + 1] = -1.0
        jerk[idx, idx + 2] = 1.0
    with single_threaded_blas():  # cached for the process: its bits must not depend on the caller's BLAS threads
        normal = lower.T @ lower + jerk_penalty * jerk.T @ jerk
        operator = np.linalg.pinv(normal) @ lower.T
    lower.setflags(write=False)
    operator.setflags(write=False)
    return lower, operator


@lru_cache(maxsize=8)
def _max_index(m: int) -> np.ndarray:
    index = np.arange(m)
    out = np.maximum(index[:, None], index[None, :])
    out.setflags(write=False)
    return out


def fit_velocity_curvature_profiles(
    reference_pose: np.ndarray, config: LQRConfig = LQRConfig()
) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """nuPlan's ``get_velocity_curvature_profiles_with_derivatives_from_poses`` for ``C`` trajectories at once.

    :param reference_pose: ``(C, N, 3)`` poses sampled at ``config.discretization_time_s``, ``N >= 4``.
    :return: velocity ``(C, N-1)``, acceleration ``(C, N-2)``, curvature ``(C, N-1)``, curvature rate ``(C, N-2)``.
    """
    with single_threaded_blas():  # one BLAS thread: faster on these small systems, and the same sums every run
        return _fit_profiles(reference_pose, config)


def _fit_profiles(
    reference_pose: np.ndarray, config: LQRConfig
) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    pose = np.asarray(reference_pose, dtype=np.float64)
    if pose.ndim != 3 or pose.shape[2] != 3 or pose.shape[1] < 4:
        raise ValueError(f"reference poses must be (C, N>=4, 3), got {pose.shape}")
    dt = config.discretization_time_s
    diff = np.diff(pose, axis=1)
    heading = pose[:, :-1, 2]
    m = diff.shape[1]
    _, operator = _fit_matrices(m, dt, config.jerk_penalty)
    along = np.cos(heading) * diff[..., 0] + np.sin(heading) * diff[..., 1]  # (C, M)
    solution = along @ operator.T
    acceleration = solution[:, 1:]
    velocity = solution[:, :1] + np.concatenate(
        [np.zeros((len(pose), 1)), np.cumsum(acceleration * dt, axis=1)], axis=1
    )
    heading_change = principal_value(diff[..., 2])
    # The curvature fit's normal matrix L^T diag(v^2) L from suffix sums of v^2 (L's rows are constant prefixes).
    squared = velocity**2
    suffix = np.cumsum(squared[:, ::-1], axis=1)[:, ::-1]  # (C, M): sum_{k >= i} v_k^2
    normal = (dt**4) * suffix[:, _max_index(m)]
    normal[:, 0, 1:] = normal[:, 1:, 0] = (dt**3) * suffix[:, 1:]
    normal[:, 0, 0] = (dt**2) * suffix[:, 0]
    normal += config.curvature_rate_penalty * np.eye(m)
    normal[:, 0, 0] += 1e-10 - config.curvature_rate_penalty  # nuPlan's INITIAL_CURVATURE_PENALTY on curvature_0
    weighted_y = velocity * heading_change
    suffix_y = np.cumsum(weighted_y[:, ::-1], axis=1)[:, ::-1]
    rhs = np.concatenate([dt * suffix_y[:, :1], (dt**2) * suffix_y[:, 1:]], axis=1)
    curvature_solution = np.linalg.solve(normal, rhs[..., None])[..., 0]
    curvature_rate = curvature_solution[:, 1:]
    curvature = curvature_solution[:, :1] + np.concatenate(
        [np.zeros((len(pose), 1)), np.cumsum(curvature_rate * dt, axis=1)], axis=1
    )
    return velocity, acceleration, curvature, curvature_rate


@lru_cache(maxsize=8)
def _horizon_sums(n: int) -> Tuple[float, ...]:
    """Sums over the lateral LQR's horizon ``k = 0..n-1`` used by its closed form."""
    k = np.arange(n, dtype=np.float64)
    t1 = k * (k - 1) / 2  # sum_{j<k} j
    t2 = (k - 1) * k * (2 * k - 1) / 6  # sum_{j<k} j^2
    return (
        float(n),
        float(k.sum()),
        float((k**2).sum()),
        float(t1.sum()),
        float((k * t1).sum()),
        float(t2.sum()),
        float((k * t2).sum()),
    )


@lru_cache(maxsize=8)
def _lateral_coefficients(n: int, dt: float, wheel_base_m: float) -> Tuple[Tuple[float, ...], ...]:
    """The lateral model's horizon sums as polynomial coefficients (see :class:`_LateralLQR`): ``sum_a`` in
    (alpha, beta), ``a_times_b_before`` and ``gain_e`` in (alpha^2, alpha beta, beta^2), ``gain_psi`` in (alpha,
    beta)."""
    s0, s1, s2, st1, skt1, st2, skt2 = _horizon_sums(n)
    inv_l = 1.0 / wheel_base_m
    return (
        (s0, s1),
        (inv_l * s1, inv_l * (st1 + s2), inv_l * skt1),
        (dt * inv_l * st1, dt * inv_l * (skt1 + st2), dt * inv_l * skt2),
        (dt * inv_l * s1, dt * inv_l * s2),
    )


@lru_cache(maxsize=8)
def _curvature_weights(n: int) -> np.ndarray:
    """``(N, 5)`` weights ``w`` of the curvature moments ``sum_k kappa_k w_k``: 1, k, c1_k, c2_k + k c1_k, k c2_k
    with ``c1_k = n - 1 - k`` and ``c2_k = sum_{j>k} j`` (so that ``sum_{j>k} (alpha + beta j) = alpha c1_k +
    beta c2_k``)."""
    k = np.arange(n, dtype=np.float64)
    c1 = n - 1 - k
    c2 = k.sum() - np.cumsum(k)
    weights = np.stack([np.ones(n), k, c1, c2 + k * c1, k * c2], axis=1)
    weights.setflags(write=False)
    return weights


class _LateralLQR:
    """nuPlan's lateral LQR for ``C`` candidates: :meth:`command` is its steering-rate command with the N-step affine
    model in closed form.

    nuPlan multiplies N per-step matrices; per step k the model is e' = e + a_k psi, psi' = psi + b_k delta + h_k,
    delta' = delta + dt u with a_k = v_k dt, b_k = a_k / L, h_k = -a_k kappa_k and v_k = v_0 + accel dt k, so
    a_k = alpha + beta k is linear in k: every sum is a polynomial in alpha and beta, with the horizon sums
    (:func:`_lateral_coefficients`) and, for the curvature terms, the ``(5, C)`` curvature moments of the window
    (:func:`_curvature_weights`) as coefficients.

    The constants are held as arrays of the candidates' shape: :meth:`command` runs at every tracker step, and numpy
    applies a Python float to a small array about twice as slowly as an array (numpy 1.23); the values, and so the
    results, are the same.
    """

    def __init__(self, candidates: int, config: LQRConfig, wheel_base_m: float) -> None:
        dt = config.discretization_time_s
        n = config.tracking_horizon
        q_e, q_psi, q_delta = config.q_lateral
        gain_delta = n * dt
        sum_a, a_times_b, gain_e, gain_psi = (
            tuple(np.full(candidates, value) for value in group) for group in _lateral_coefficients(n, dt, wheel_base_m)
        )
        (self.s0, self.s1), (self.b_aa, self.b_ab, self.b_bb) = sum_a, a_times_b
        (self.e_aa, self.e_ab, self.e_bb), (self.p_a, self.p_b) = gain_e, gain_psi
        self.dt, self.inv_wheel_base, self.q_e, self.q_psi = (
            np.full(candidates, value) for value in (dt, 1.0 / wheel_base_m, q_e, q_psi)
        )
        self.q_gain_delta = np.full(candidates, q_delta * gain_delta)
        self.delta_denominator = np.full(candidates, q_delta * gain_delta**2 + config.r_lateral)

    def command(
        self,
        lateral_error: np.ndarray,
        heading_error: np.ndarray,
        steering: np.ndarray,
        velocity0: np.ndarray,
        acceleration_cmd: np.ndarray,
        curvature_moments: np.ndarray,
    ) -> np.ndarray:
        """``(C,)`` steering-rate commands [rad/s] from the ``(C,)`` errors [m, rad], steering angles [rad], speeds
        [m/s] and acceleration commands [m/s^2], and the ``(5, C)`` curvature moments of the window."""
        dt = self.dt
        alpha = velocity0 * dt
        beta = acceleration_cmd * dt * dt
        aa, ab, bb = alpha * alpha, alpha * beta, beta * beta
        sum_a = alpha * self.s0 + beta * self.s1
        a_times_b_before = aa * self.b_aa + ab * self.b_ab + bb * self.b_bb
        gain_e = aa * self.e_aa + ab * self.e_ab + bb * self.e_bb
        gain_psi = alpha * self.p_a + beta * self.p_b
        # sum_k h_k = -sum_k a_k kappa_k and sum_k h_k sum_{j>k} a_j, from the curvature moments
        m0, m1, m2, m3, m4 = curvature_moments
        h_sum = -(alpha * m0 + beta * m1)
        a_times_h_before = -(aa * m2 + ab * m3 + bb * m4)
        free_e = lateral_error + heading_error * sum_a + steering * a_times_b_before + a_times_h_before
        free_psi = principal_value(heading_error + steering * sum_a * self.inv_wheel_base + h_sum)
        free_delta = principal_value(steering)
        q_e, q_psi = self.q_e, self.q_psi
        numerator = q_e * gain_e * free_e + q_psi * gain_psi * free_psi + self.q_gain_delta * free_delta
        denominator = q_e * gain_e**2 + q_psi * gain_psi**2 + self.delta_denominator
        return -numerator / denominator


def simulate_tracking(
    reference_pose: np.ndarray,
    initial_state: EgoDynamicState,
    steps: int,
    lqr: LQRConfig = LQRConfig(),
    bicycle: BicycleConfig = BicycleConfig(),
    vehicle: VehicleParameters = PACIFICA,
) -> Rollout:
    """Track ``C`` reference trajectories from the same initial state for ``steps`` controller steps.

    :param reference_pose: ``(C, N, 3)`` rear-axle poses at ``t = 0, dt, ..., (N-1) dt`` (global frame), ``N >= 4``;
        index 0 is the reference at the current time.
    :param initial_state: the ego now.
    :param steps: number of steps ``H`` to simulate (the scorer uses 40 = 4 s).
    """
    reference = np.asarray(reference_pose, dtype=np.float64)
    velocity_profile, _, curvature_profile, _ = fit_velocity_curvature_profiles(reference, lqr)
    c = reference.shape[0]
    last = velocity_profile.shape[1] - 1
    dt = lqr.discretization_time_s
    horizon = lqr.tracking_horizon
    wheel_base = vehicle.wheel_base_m

    x = np.full(c, float(initial_state.pose[0]))
    y = np.full(c, float(initial_state.pose[1]))
    heading = np.full(c, float(initial_state.pose[2]))
    speed = np.full(c, float(initial_state.speed_mps))
    accel = np.full(c, float(initial_state.acceleration_mps2))
    steer = np.full(c, float(initial_state.steering_angle_rad))
    yaw_rate = np.full(c, float(initial_state.yaw_rate_rps))

    out = np.empty((7, steps + 1, c))  # x, y, heading, speed, acceleration, steering, yaw rate per step
    out[:, 0] = np.array([x, y, heading, speed, accel, steer, yaw_rate])
    yaw_accel = np.zeros((steps + 1, c))
    window = np.arange(horizon)
    accel_gain = dt / (dt + bicycle.accel_time_constant_s)
    steer_gain = dt / (dt + bicycle.steering_angle_time_constant_s)
    max_steer = bicycle.max_steering_angle_rad
    # Everything the loop reads from the reference, gathered once for all steps (the same values, fewer calls).
    ref_index = np.minimum(np.arange(steps), reference.shape[1] - 1)
    ref_x, ref_y, ref_heading = (np.ascontiguousarray(reference[:, ref_index, j].T) for j in range(3))  # (H, C)
    ref_sin, ref_cos = np.sin(ref_heading), np.cos(ref_heading)
    reference_speeds = np.ascontiguousarray(velocity_profile[:, np.minimum(np.arange(steps) + horizon, last)].T)
    windows = np.minimum(np.arange(steps)[:, None] + window[None, :], last)  # (H, N)
    curvature_windows = np.transpose(curvature_profile[:, windows], (1, 0, 2))  # (H, C, N)
    curvature_moments = np.ascontiguousarray(np.moveaxis(curvature_windows @ _curvature_weights(horizon), 2, 1))
    b_long = horizon * dt
    # The loop's constants as arrays of the candidates' shape (see _LateralLQR: the same values, fewer slow calls).
    long_gain = np.full(c, b_long * lqr.q_longitudinal)
    long_denominator = np.full(c, b_long * b_long * lqr.q_longitudinal + lqr.r_longitudinal)
    stop_speed = np.full(c, lqr.stopping_velocity_mps)
    step_s, accel_gain, steer_gain = (np.full(c, value) for value in (dt, accel_gain, steer_gain))
    wheel_base_m, min_steer, max_steer = (np.full(c, value) for value in (wheel_base, -max_steer, max_steer))
    lateral_lqr = _LateralLQR(c, lqr, wheel_base)
    # The bicycle's yaw rate from the current speed and steering angle (the one it turns at in the next step).
    kinematic_yaw_rate = speed * np.tan(steer) / wheel_base_m
    for i in range(steps):
        reference_speed = reference_speeds[i]
        lateral_error = (y - ref_y[i]) * ref_cos[i] - (x - ref_x[i]) * ref_sin[i]
        heading_error = principal_value(heading - ref_heading[i])
        accel_cmd = -(long_gain * (speed - reference_speed)) / long_denominator
        steer_rate_cmd = lateral_lqr.command(
            lateral_error, heading_error, steer, speed, accel_cmd, curvature_moments[i]
        )
        stopping = (reference_speed <= stop_speed) & (speed <= stop_speed)
        if stopping.any():
            accel_cmd = np.where(stopping, -lqr.stopping_proportional_gain * (speed - reference_speed), accel_cmd)
            steer_rate_cmd = np.where(stopping, 0.0, steer_rate_cmd)

        # Kinematic bicycle: first-order lags, then Euler integration from the old pose, speed and steering angle.
        new_accel = accel + accel_gain * (accel_cmd - accel)
        steer_rate = (steer + steer_gain * (step_s * steer_rate_cmd) - steer) / step_s
        x = x + speed * np.cos(heading) * step_s
        y = y + speed * np.sin(heading) * step_s
        heading = principal_value(heading + kinematic_yaw_rate * step_s)
        speed = speed + new_accel * step_s
        steer = clamp(steer + steer_rate * step_s, min_steer, max_steer)
        kinematic_yaw_rate = speed * np.tan(steer) / wheel_base_m
        yaw_accel[i + 1] = (kinematic_yaw_rate - yaw_rate) / step_s
        yaw_rate = kinematic_yaw_rate
        accel = new_accel
        out[:, i + 1] = x, y, heading, speed, accel, steer, yaw_rate
    out = out.transpose(0, 2, 1)  # (7, C, H + 1)

    return Rollout(
        time_s=np.arange(steps + 1) * dt,
        pose=np.stack([out[0], out[1], out[2]], axis=-1),
        speed_mps=out[3],
        acceleration_mps2=out[4],
        steering_angle_rad=out[5],
        yaw_rate_rps=out[6],
        yaw_acceleration_rps2=np.ascontiguousarray(yaw_accel.T),
    )
