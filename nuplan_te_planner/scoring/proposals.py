"""Centre-line proposals in the manner of PDM-Closed: lateral offsets x target speeds along the route, IDM-driven.

Each proposal follows the route path (:class:`~nuplan_te_planner.scoring.scene_map.ReferencePath`) shifted
sideways by an offset (the ego's current offset blends into it over the distance covered in ``offset_settle_s`` at
the current speed, at least ``offset_settle_min_m``), with its speed given by the
Intelligent Driver Model towards ``fraction x speed limit``. The IDM's leaders are the agents inside the proposal's
corridor ahead (moving along the path at their current along-path speed) and red lights on the path (standing still
at the connector's entry). One more proposal brakes to a standstill on the route path (``stop_deceleration_mps2``),
and where an agent's forecast crosses the path ahead another stops short of the crossing (``yield_*``). All
proposals are integrated together (vectorised over proposals and leaders).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np

from nuplan_te_planner.angles import wrap_angle
from nuplan_te_planner.arrays import clamp
from nuplan_te_planner.control import PACIFICA, VehicleParameters
from nuplan_te_planner.scene import Scene
from nuplan_te_planner.scoring.forecasts import AgentForecasts, headings_from_positions
from nuplan_te_planner.scoring.scene_map import ReferencePath, ScoringMap

#: The largest heading of the ego to the route path [rad] a lane change's blend starts from (its slope's tangent).
MAX_LANE_CHANGE_SLOPE_RAD = 0.3


@dataclass(frozen=True)
class ProposalConfig:
    """PDM-Closed's proposal grid and IDM parameters."""

    lateral_offsets_m: Tuple[float, ...] = (-1.0, 0.0, 1.0)
    speed_fractions: Tuple[float, ...] = (0.2, 0.4, 0.6, 0.8, 1.0)
    default_speed_limit_mps: float = 15.0
    max_acceleration_mps2: float = 1.5
    comfortable_deceleration_mps2: float = 3.0
    max_deceleration_mps2: float = 4.05
    time_headway_s: float = 1.5
    min_gap_m: float = 1.0
    acceleration_exponent: float = 4.0
    #: The ego's current lateral offset blends into the proposal's over the distance the ego covers in this time at
    #: its current speed, and never over less than ``offset_settle_min_m``: a blend over distance, not time, so that
    #: a slow or stopping proposal does not crab sideways (its headings, taken from its positions, would point across
    #: the lane and the tracker would steer it off the road).
    offset_settle_s: float = 3.0
    offset_settle_min_m: float = 10.0
    #: Lane changes: one more row of the grid's speed fractions at the lateral offset of each route lane beside the
    #: ego's (the nearest each side: same direction, its centre line ``lane_change_offset_range_m`` to the side,
    #: :meth:`~nuplan_te_planner.scoring.scene_map.ScoringMap.lanes_beside_route`), blended in over the
    #: distance covered in ``lane_change_settle_s`` at the current speed (at least ``lane_change_settle_min_m``),
    #: behind the leaders of that lane's corridor. PDM-Closed has none: its grid stays within 1 m of the route
    #: path, so an ego behind a slow vehicle follows it to the end of the scenario whatever the lane beside it
    #: holds. The scorer decides, as for every proposal (a gap too short fails its collision and time-to-collision
    #: checks). False: the grid alone (docs/design.md).
    lane_changes: bool = False
    lane_change_offset_range_m: Tuple[float, float] = (2.5, 5.0)
    lane_change_max_heading_deg: float = 20.0
    lane_change_settle_s: float = 4.0
    lane_change_settle_min_m: float = 20.0
    #: Subtracted from a lane change's total score when the planner picks its candidate (totals are in [0, 1]): a
    #: lane change must gain about 6% of progress over the best candidate that stays (progress weighs 5 of 16), so
    #: that the ego does not weave between lanes for centimetres of progress.
    lane_change_cost: float = 0.02
    #: A begun lane change is kept (the planner's ``committed_lane_id``: the lane the last step's pick changed
    #: into): while a lane change into that lane is proposed, it pays no ``lane_change_cost`` and every other
    #: candidate pays it instead, so that turning back (or to the other side) must gain as much as starting did.
    #: Without it the cost holds the ego in the lane its rear axle is in, so that a lane change that won one step
    #: was turned back from at the next before the ego crossed the line and the ego drove between two lanes
    #: (docs/design.md). False: every step decides afresh.
    lane_change_commitment: bool = True
    #: No lane change starts below this speed [m/s] (one begun goes on): lane-change rows that won single steps
    #: at 1-3 m/s in queues, where a gap beside is a gap for a moment only.
    lane_change_min_speed_mps: float = 3.0
    corridor_margin_m: float = 0.5
    #: One more proposal, on the route path itself (offset 0), that brakes to a standstill at this rate [m/s^2]
    #: (harder where a leader asks for it); None: PDM-Closed's grid alone. PDM-Closed's slowest proposal drives on
    #: at 20% of the speed limit, so where the agents to yield to are no IDM leaders (oncoming traffic in a left
    #: turn, a pedestrian about to cross) no proposal waits; this one does (docs/design.md).
    stop_deceleration_mps2: Optional[float] = 2.0
    #: Where an agent's forecast (any mode, up to ``yield_horizon_s``) crosses the route path ahead inside the ego's
    #: corridor, not driving along it (crossing, oncoming, a pedestrian on a crosswalk), one more proposal (on the
    #: route path, after the stopping one) drives on at ``yield_speed_fraction`` of the limit and stops in front of
    #: the first such place (the IDM with a standing leader there): the ego waits at the edge of the conflict, not in
    #: it. The agents that drive along the path are the grid's IDM leaders already. None: no yielding proposal.
    yield_horizon_s: Optional[float] = 6.0
    yield_speed_fraction: float = 0.6
    yield_max_heading_offset_deg: float = 45.0
    #: Every proposal's desired speed is capped where the route path curves: at most this lateral acceleration
    #: [m/s^2] on the curve, reached by braking at ``curve_deceleration_mps2`` from where the curve is still ahead
    #: (curvature measured as the heading change over ``curve_window_m``). PDM-Closed has no such cap and drives a
    #: junction turn at the speed limit's fraction; at 8 m/s on a 10 m radius the tracker swings 1 m wide and off
    #: the road (docs/design.md). None: no cap.
    max_lateral_acceleration_mps2: Optional[float] = 3.0
    curve_deceleration_mps2: float = 0.5
    curve_window_m: float = 4.0


def centerline_proposals(
    scene: Scene,
    scoring_map: ScoringMap,
    forecasts: AgentForecasts,
    steps: int,
    dt: float,
    config: ProposalConfig = ProposalConfig(),
    vehicle: VehicleParameters = PACIFICA,
) -> Optional[np.ndarray]:
    """``(P, steps + 1, 3)`` rear-axle poses (global), index 0 = the ego now; None when there is no route path.
    The offsets x speed fractions grid in that order, then the lane changes' rows (``lane_changes``: each lane
    beside the ego's, left first, x the speed fractions), then the stopping proposal (when configured), then the
    yielding one (when an agent's forecast crosses the path ahead; so ``P`` varies from step to step)."""
    rows = centerline_proposal_rows(scene, scoring_map, forecasts, steps, dt, config, vehicle)
    return None if rows is None else rows[0]


def centerline_proposal_rows(
    scene: Scene,
    scoring_map: ScoringMap,
    forecasts: AgentForecasts,
    steps: int,
    dt: float,
    config: ProposalConfig = ProposalConfig(),
    vehicle: VehicleParameters = PACIFICA,
    committed_lane_id: Optional[str] = None,
) -> Optional[Tuple[np.ndarray, np.ndarray]]:
    """:func:`centerline_proposals` and ``(P,)`` the lane id each changes into (``""`` for those that change no
    lane); None without a route path.

    :param committed_lane_id: the lane a lane change begun at an earlier step changes into: its rows (or those of
        the lane's next segments, :meth:`~nuplan_te_planner.scoring.scene_map.ScoringMap.lanes_following`) are
        proposed below ``lane_change_min_speed_mps`` too.
    """
    path = scoring_map.route_path
    if path is None:
        return None
    ego = scene.ego.current_pose
    speed0 = max(float(scene.ego.velocity_body[-1, 0]), 0.0)
    s0_arr, d0_arr = path.project(ego[None, :2])
    s0, d0 = float(s0_arr[0]), float(d0_arr[0])
    limit = (
        float(np.interp(s0, path.arc_m, path.speed_limit_mps)) if np.isfinite(path.speed_limit_mps).all() else np.nan
    )
    if not np.isfinite(limit) or limit <= 0:
        limit = config.default_speed_limit_mps
    row_offsets = np.asarray(config.lateral_offsets_m, dtype=np.float64)
    lane_change_offsets, lane_change_ids = np.zeros(0), np.zeros(0, dtype=object)
    if config.lane_changes:
        beside_m, beside_ids = scoring_map.lanes_beside_route(
            ego[:2], config.lane_change_offset_range_m, np.deg2rad(config.lane_change_max_heading_deg)
        )
        beside_ids = np.array(beside_ids, dtype=object)
        # below the speed a lane change may start at, only the begun one's lane (or the next segment of it) stays
        continuing = np.isin(beside_ids, np.array(scoring_map.lanes_following(committed_lane_id), dtype=object))
        keep = (speed0 >= config.lane_change_min_speed_mps) | continuing
        lane_change_offsets, lane_change_ids = beside_m[keep], beside_ids[keep]
    row_offsets = np.concatenate([row_offsets, lane_change_offsets])
    row_lanes = np.concatenate([np.full(len(config.lateral_offsets_m), "", dtype=object), lane_change_ids])
    offsets = np.repeat(row_offsets, len(config.speed_fractions))
    targets = np.tile(np.asarray(config.speed_fractions, dtype=np.float64), len(row_offsets)) * limit
    target_lane = np.repeat(row_lanes, len(config.speed_fractions))
    lane_change = target_lane != ""
    stopping = np.zeros(len(offsets), dtype=bool)
    if config.stop_deceleration_mps2 is not None:
        offsets, targets = np.append(offsets, 0.0), np.append(targets, 0.0)
        stopping = np.append(stopping, True)
    # The yielding proposal (when an agent's forecast crosses the path ahead): on the route path, stopping at the
    # crossing's edge (a standing leader of its own, below) behind the same leaders as the grid's.
    yield_m = np.inf
    if config.yield_horizon_s is not None:
        yield_m = _yield_arc_m(path, forecasts, s0 + vehicle.front_length_m, dt, config, vehicle)
    if np.isfinite(yield_m):
        offsets, targets = np.append(offsets, 0.0), np.append(targets, config.yield_speed_fraction * limit)
        stopping = np.append(stopping, False)
    p = len(offsets)
    lane_change = np.concatenate([lane_change, np.zeros(p - len(lane_change), dtype=bool)])
    target_lane = np.concatenate([target_lane, np.full(p - len(target_lane), "", dtype=object)])

    # Leaders: agents ahead inside each proposal's corridor, and red lights on the path.
    front = s0 + vehicle.front_length_m
    lead_s = np.zeros((p, 0))
    lead_v = np.zeros((p, 0))
    if len(forecasts):
        best_mode = np.argmax(forecasts.probability, axis=1)
        pose_now = forecasts.pose[np.arange(len(forecasts)), best_mode, 0]
        speed_now = forecasts.speed_mps[np.arange(len(forecasts)), best_mode, 0]
        s_a, d_a = path.project(pose_now[:, :2])
        _, path_heading = path.sample(s_a)
        along = speed_now * np.cos(pose_now[:, 2] - path_heading)
        half_length = forecasts.size_m[:, 0] / 2.0
        half_width = forecasts.size_m[:, 1] / 2.0
        ahead = (s_a - half_length > front) & (s_a < path.length_m)
        corridor = np.abs(d_a[None, :] - offsets[:, None]) < (
            vehicle.width_m / 2 + half_width[None, :] + config.corridor_margin_m
        )
        relevant = corridor & ahead[None, :]
        lead_s = np.where(relevant, (s_a - half_length)[None, :], np.inf)
        lead_v = np.where(relevant, np.maximum(along, 0.0)[None, :], 0.0)
    if np.isfinite(yield_m):
        column = np.full((p, 1), np.inf)
        column[-1] = yield_m
        lead_s = np.concatenate([lead_s, column], axis=1)
        lead_v = np.concatenate([lead_v, np.zeros((p, 1))], axis=1)
    stops = path.red_light_stops_m[path.red_light_stops_m > front] if len(path.red_light_stops_m) else np.zeros(0)
    if len(stops):
        lead_s = np.concatenate([lead_s, np.repeat(stops[None, :], p, axis=0)], axis=1)
        lead_v = np.concatenate([lead_v, np.zeros((p, len(stops)))], axis=1)

    # The proposal's lateral offset [m, left positive] along its way: the ego's offset d0 blends into the proposal's
    # with a smoothstep over the first ``settle_m`` of route-path arc. The IDM's speed is along the proposal itself:
    # an offset d from a path of curvature k is (1 - d k) times as long as the path (longer outside a turn), so the
    # route-path arc advances by the distance over that.
    settle_m = np.where(
        lane_change,
        max(config.lane_change_settle_s * speed0, config.lane_change_settle_min_m),
        max(config.offset_settle_s * speed0, config.offset_settle_min_m),
    )
    # The time loop below calls numpy ~45 times per step on arrays of P values, where a Python float operand costs
    # as much as the arithmetic (numpy 1.23 adds a float to an array 2.4x slower than an array of the same shape):
    # its constants are arrays of the proposals' shape, with the same values, so the results are the same.
    zero, one, two, three, half = (np.full(p, value) for value in (0.0, 1.0, 2.0, 3.0, 0.5))
    ego_arc, settle, blend_span = np.full(p, s0), settle_m, d0 - offsets
    # A lane change starts at the ego's lateral slope to the path (a cubic Hermite blend: the smoothstep plus the
    # slope's term), so that one begun at the last step goes on rather than restarting parallel to the path at every
    # step (which would stretch it over the whole horizon); the grid keeps PDM-Closed's blend (slope 0).
    _, path_heading0 = path.sample(np.array([s0]))
    slope0 = np.tan(
        clamp(wrap_angle(ego[2] - float(path_heading0[0])), -MAX_LANE_CHANGE_SLOPE_RAD, MAX_LANE_CHANGE_SLOPE_RAD)
    )
    slope_span = np.where(lane_change, slope0 * settle_m, 0.0)

    def lateral_at(arc_m: np.ndarray) -> np.ndarray:
        x = clamp((arc_m - ego_arc) / settle, zero, one)
        return offsets + blend_span * (one - (three * x**2 - two * x**3)) + slope_span * (x * (one - x) ** 2)

    # Everything of the leaders that does not depend on the ego's state, for all steps at once: the nearest leader
    # of a proposal is the one with the smallest position (its gap is position - the proposal's front).
    if lead_s.shape[1]:
        position = lead_s[None] + lead_v[None] * (np.arange(steps) * dt)[:, None, None]  # (steps, P, L)
        nearest = np.argmin(position, axis=2)[..., None]
        nearest_s = np.take_along_axis(position, nearest, axis=2)[..., 0]  # (steps, P)
        nearest_v = np.take_along_axis(np.broadcast_to(lead_v, position.shape), nearest, axis=2)[..., 0]

    speed_scale = np.maximum(targets, 0.1)
    curve_cap = _curve_speed_cap(path, s0, max(limit, speed0) * steps * dt + 10.0, config)
    a_max, b = config.max_acceleration_mps2, config.comfortable_deceleration_mps2
    min_speed_scale, min_gap_divisor = np.full(p, 0.1), np.full(p, 0.1)
    step_s, accel_max = np.full(p, dt), np.full(p, a_max)
    accel_min = np.full(p, -config.max_deceleration_mps2)
    front_m, min_gap = np.full(p, vehicle.front_length_m), np.full(p, config.min_gap_m)
    headway = np.full(p, config.time_headway_s)
    braking_scale = np.full(p, 2.0 * np.sqrt(a_max * b))
    exponent = config.acceleration_exponent
    curvature = path.curvature
    s = np.full(p, s0)
    v = np.full(p, speed0)
    s_hist = np.empty((steps + 1, p))
    s_hist[0] = s
    braking_free = -config.stop_deceleration_mps2 / a_max if stopping.any() else None
    for k in range(steps):
        scale = speed_scale if curve_cap is None else np.minimum(speed_scale, np.maximum(curve_cap(s), min_speed_scale))
        free = one - (v / scale) ** exponent
        if braking_free is not None:
            free[stopping] = braking_free
        if lead_s.shape[1]:
            g = np.maximum(nearest_s[k] - (s + front_m), min_gap_divisor)
            desired = min_gap + v * headway + v * (v - nearest_v[k]) / braking_scale
            # without a leader the gap is inf and this is 0 (what a mask by has_leader would give)
            interaction = (np.maximum(desired, zero) / g) ** 2
            accel = clamp(accel_max * (free - interaction), accel_min, accel_max)
        else:
            accel = clamp(accel_max * free, accel_min, accel_max)
        v_next = np.maximum(v + accel * step_s, zero)
        stretch = one - lateral_at(s) * curvature(s)
        s = s + half * (v + v_next) * step_s / clamp(stretch, half, two)
        v = v_next
        s_hist[k + 1] = s
    s_hist = s_hist.T

    xy, heading = path.sample(s_hist)
    normal = np.stack([-np.sin(heading), np.cos(heading)], -1)
    xy = xy + lateral_at(s_hist.T).T[..., None] * normal
    xy[:, 0] = ego[:2]
    yaw = headings_from_positions(xy, np.full(p, ego[2]), min_step_m=0.02)
    return np.concatenate([xy, yaw[..., None]], axis=-1), target_lane


def _curve_speed_cap(path: ReferencePath, s0: float, reach_m: float, config: ProposalConfig):
    """The speed cap [m/s] of the route path's curves as a function of route-path arc ``s`` (vectorised), over the
    ``reach_m`` ahead of ``s0``; None without a cap (not configured, or no curve there). At each place the cap is
    the lowest over the curves ahead of ``sqrt(a_lat / curvature)``, raised by what braking at
    ``curve_deceleration_mps2`` over the distance to them allows."""
    if config.max_lateral_acceleration_mps2 is None:
        return None
    arc = s0 + np.arange(0.0, reach_m + 1.0, 1.0)  # 1 m grid
    half = 0.5 * config.curve_window_m
    _, behind = path.sample(arc - half)
    _, ahead = path.sample(arc + half)
    curvature = np.abs(ahead - behind) / config.curve_window_m  # the headings are unwrapped along the path
    curve_speed = np.sqrt(config.max_lateral_acceleration_mps2 / np.maximum(curvature, 1e-9))
    if not np.isfinite(curve_speed).any() or curve_speed.min() > 1e3:
        return None
    # cap_i = min_j>=i sqrt(v_j^2 + 2 b (s_j - s_i)): a suffix minimum of v_j^2 + 2 b s_j, less 2 b s_i
    reach_sq = np.minimum(curve_speed, 1e3) ** 2 + 2.0 * config.curve_deceleration_mps2 * (arc - s0)
    suffix = np.minimum.accumulate(reach_sq[::-1])[::-1]
    cap = np.sqrt(np.maximum(suffix - 2.0 * config.curve_deceleration_mps2 * (arc - s0), 0.0))
    return lambda s: np.interp(s, arc, cap)


def _yield_arc_m(
    path: ReferencePath,
    forecasts: AgentForecasts,
    front_m: float,
    dt: float,
    config: ProposalConfig,
    vehicle: VehicleParameters,
) -> float:
    """Route-path arc [m] of the first place ahead of the ego's front (``front_m``) that an agent's forecast enters
    inside the ego's corridor while not driving along the path (its heading more than
    ``yield_max_heading_offset_deg`` from the path's there), within ``yield_horizon_s``; inf if there is none."""
    if len(forecasts) == 0:
        return np.inf
    steps = min(forecasts.pose.shape[2], int(round(config.yield_horizon_s / dt)) + 1)
    pose = forecasts.pose[:, :, :steps]  # (A, M, T, 3)
    reach = (
        vehicle.width_m / 2 + 0.5 * np.hypot(forecasts.size_m[:, 0], forecasts.size_m[:, 1]) + config.corridor_margin_m
    )
    # Only the poses that may lie within reach of the path and may head across it can conflict: project those (the
    # same result, a fraction of the work in dense traffic: on a straight road, traffic along it is never projected);
    # the others keep s = NaN and d = inf, which never conflict.
    flat = pose.reshape(-1, 3)
    max_offset_rad = np.deg2rad(config.yield_max_heading_offset_deg)
    near = path.may_head_across(flat[:, 2], max_offset_rad)
    near[near] = path.may_be_within(flat[near, :2], float(reach.max()))
    s_flat, d_flat, offset_flat = np.full(len(flat), np.nan), np.full(len(flat), np.inf), np.zeros(len(flat))
    if near.any():
        s_flat[near], d_flat[near] = path.project(flat[near, :2])
        _, path_heading = path.sample(s_flat[near])
        offset_flat[near] = np.abs(wrap_angle(flat[near, 2] - path_heading))
    s_a, d_a, offset = (a.reshape(pose.shape[:3]) for a in (s_flat, d_flat, offset_flat))
    conflict = (
        (np.abs(d_a) < reach[:, None, None])
        & (offset > max_offset_rad)
        & (s_a > front_m)
        & (s_a < path.length_m)
        & np.isfinite(s_a)
    )
    if not conflict.any():
        return np.inf
    half_length = 0.5 * np.hypot(forecasts.size_m[:, 0], forecasts.size_m[:, 1])
    first = np.where(conflict, s_a - half_length[:, None, None], np.inf).min()
    return float(max(first, front_m))
