"""nuPlan's closed-loop metrics over candidate rollouts, and the PDM-style total score.

Each candidate's rollout (LQR tracker + kinematic bicycle, :mod:`nuplan_te_planner.control`) is scored over the
scoring horizon against the agents' forecasts and the map, with nuPlan's definitions and thresholds
(``nuplan/planning/metrics/evaluation_metrics/common/`` and ``script/config/common/simulation_metric/``):

* ``no_ego_at_fault_collisions``: the first overlap of the ego box with each agent (SAT on boxes, after a bounding-
  circle filter) is classified as nuPlan does: ego stopped (<= 0.05 m/s): not at fault; agent stopped or static: at
  fault; agent behind (> 150 deg from the ego's heading): not at fault; agent touching the front bumper: at fault;
  otherwise lateral, at fault when the ego is not within one lane or two connected lanes (lane change, off-road).
  Score ``max(0, 1 - n / (threshold + 1))`` per class (vehicles 0, VRUs 0, objects 1: one object collision = 0.5),
  multiplied. Agents the ego already overlaps now are ignored (nuPlan counts a track's collision once). Red lights
  on the route are boxes at the connectors' entry and count like a vehicle (PDM-Closed's rule).
* ``drivable_area_compliance``: every ego corner within 0.3 m of the drivable area.
* ``driving_direction_compliance``: movement along the baseline of the lane the ego centre is in, summed over 1 s
  windows; the worst backward movement < 2 m scores 1, < 6 m 0.5, else 0.
* ``ego_progress``: progress along the route path, ``min(1, max(p, 2) / max(p_best, 2))`` (0 below -2 m) where
  ``p_best`` is the best progress among the candidates that pass the multiplicative metrics and keep the time-to-
  collision bound (nuPlan compares with the expert; a planner has no expert; PDM-Closed compares with the best
  proposal that passes the multipliers, ``progress_reference="multipliers"``).
  ``ego_is_making_progress``: ratio >= 0.2.
* ``time_to_collision_within_bound``: nuPlan's constant-velocity projection of the ego and of the agents ahead (or not
  behind, when the ego is between lanes or in an intersection) at every state; a collision within 0.95 s scores 0.
  With ``ttc_margin_s`` (the planner's, 0 in nuPlan's metrics) the bound is 0.95 s + the margin wherever a candidate
  that passes the multipliers keeps it; with ``ttc_graded_when_none_keeps`` (the planner's), where none keeps even
  nuPlan's bound, a candidate scores the fraction of its rollout before its first violation.
* ``speed_limit_compliance``: ``max(0, 1 - sum(overspeed) dt / (2.23 m/s * duration))``.
* ``ego_is_comfortable``: nuPlan's six bounds on Savitzky-Golay filtered signals (scipy, nuPlan's windows), over the
  executed history's last ``comfort_history_s`` followed by the rollout when the history is given (nuPlan judges the
  driven series). As in nuPlan's simulation the lateral acceleration is the rear-axle one, which the kinematic
  bicycle keeps at 0.

With ``weighted`` forecasts an agent has several modes: the collision and TTC metrics become expectations over its
modes (agents independent): ``prod_a (1 - P_a)`` where ``P_a`` is the probability of the at-fault collision (or TTC
violation) with agent ``a``. With ``hedged`` forecasts (:attr:`AgentForecasts.worst_case`) ``P_a`` is 1 when the
collision (or violation) happens in any of the agent's modes.

``total = collisions * drivable * direction * making_progress * (5 progress + 5 ttc + 4 speed + 2 comfort) / 16``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from typing import Dict, Optional, Tuple

import numpy as np
from scipy.signal import savgol_filter

from nuplan_te_planner.angles import principal_value
from nuplan_te_planner.arrays import single_threaded_blas
from nuplan_te_planner.control import PACIFICA, Rollout, VehicleParameters
from nuplan_te_planner.scene import AgentType, EgoHistory
from nuplan_te_planner.scoring.forecasts import AgentForecasts
from nuplan_te_planner.scoring.geometry import (
    apart_along_first_axes,
    box_corners,
    polygons_overlap,
    relative_angle,
    segment_as_polygon,
)
from nuplan_te_planner.scoring.scene_map import ScoringMap
from nuplan_te_planner.timing import timed

MULTIPLICATIVE_METRICS = (
    "no_ego_at_fault_collisions",
    "drivable_area_compliance",
    "driving_direction_compliance",
    "ego_is_making_progress",
)
WEIGHTED_METRICS = ("ego_progress", "time_to_collision_within_bound", "speed_limit_compliance", "ego_is_comfortable")
METRICS = MULTIPLICATIVE_METRICS + WEIGHTED_METRICS
#: Executed steps before now that ``ego_is_comfortable`` still judges: half of nuPlan's longest filter window (15
#: samples), the past samples whose filtered values the rollout still changes.
COMFORT_JUDGED_HISTORY_STEPS = 7
#: The choices of :attr:`ScorerConfig.progress_reference`.
PROGRESS_REFERENCES = ("multipliers", "multipliers_and_ttc")
#: The timed groups of :meth:`CandidateScorer.score`: the ego's lane / connector membership (shared by the others),
#: collisions (with red-light boxes), drivable area, driving direction and speed limit, TTC, comfort, progress.
METRIC_GROUPS = tuple(
    f"metrics.{name}" for name in ("areas", "collisions", "drivable", "lanes", "ttc", "comfort", "progress")
)


@dataclass(frozen=True)
class ComfortBounds:
    """nuPlan's ``ego_is_comfortable`` bounds."""

    min_lon_accel_mps2: float = -4.05
    max_lon_accel_mps2: float = 2.40
    max_abs_lat_accel_mps2: float = 4.89
    max_abs_jerk_mps3: float = 8.37
    max_abs_lon_jerk_mps3: float = 4.13
    max_abs_yaw_rate_rps: float = 0.95
    max_abs_yaw_accel_rps2: float = 1.93


@dataclass(frozen=True)
class ScorerConfig:
    """Every threshold, multiplier and weight of the candidate score (nuPlan's values by default)."""

    horizon_s: float = 4.0
    max_violation_vehicle: int = 0
    max_violation_vru: int = 0
    max_violation_object: int = 1
    red_lights_are_obstacles: bool = True
    stopped_speed_mps: float = 0.05
    agent_behind_angle_deg: float = 150.0
    agent_ahead_angle_deg: float = 30.0
    drivable_area_tolerance_m: float = 0.3
    driving_direction_compliance_m: float = 2.0
    driving_direction_violation_m: float = 6.0
    driving_direction_window_s: float = 1.0
    progress_threshold_m: float = 2.0
    making_progress_ratio: float = 0.2
    #: Count a candidate's progress only up to the first step at which its centre leaves the route's lanes and
    #: connectors (nuPlan credits progress along the expert route only); False: the projection of its last pose on
    #: the route path, wherever it went (PDM-Closed's measure, whose proposals follow the route anyway).
    progress_on_route_only: bool = False
    #: Which candidates set the reference of ``ego_progress`` when none is given: ``"multipliers"``, the best
    #: progress among those that pass the collision, drivable-area and driving-direction multipliers (PDM-Closed);
    #: ``"multipliers_and_ttc"``, among those that also keep the time-to-collision bound (the ``"multipliers"`` set
    #: when none does). With ``"multipliers"`` a candidate that rushes in front of an agent sets the yardstick, and
    #: a yielding candidate, whose progress is then below ``making_progress_ratio`` of it, is multiplied by 0:
    #: the planner gives up yielding and cuts in (Synth14 turns and crossings, docs/design.md).
    progress_reference: str = "multipliers_and_ttc"
    ttc_bound_s: float = 0.95
    #: Seconds added to ``ttc_bound_s`` where any candidate that passes the multipliers keeps the longer bound (the
    #: planner's margin; 0 in nuPlan's metrics). The executed path lags a candidate's open-loop rollout (each step
    #: replans from the state reached), so a gap that a rollout clears by a hair is missed when driven; where no
    #: candidate keeps the margin, nuPlan's bound decides, so the margin never leaves the planner without a choice.
    ttc_margin_s: float = 0.0
    #: Where no candidate that passes the multipliers keeps nuPlan's bound, grade ``time_to_collision_within_bound``
    #: by how late in its rollout a candidate first breaks it (``first violating state / states``; 1 where it never
    #: does) instead of 0 for all (False: nuPlan's metric, 0 or 1). With 0 for all, progress alone decides, and an
    #: ego that is braking for a pedestrian stepping out gives up braking and drives into the bound; the grade keeps
    #: the candidate that puts the violation furthest off (the planner's scorer sets it; docs/design.md).
    ttc_graded_when_none_keeps: bool = False
    ttc_step_s: float = 0.1
    #: Seconds of the ego's executed history put in front of each rollout for ``ego_is_comfortable`` (0: the
    #: rollout alone). nuPlan filters and bounds the driven series as a whole, so a rollout that brakes right after
    #: an executed acceleration breaks the jerk bound there although, on its own, it starts smoothly. The signals are
    #: filtered over history + rollout and judged from :data:`COMFORT_JUDGED_HISTORY_STEPS` before now on.
    comfort_history_s: float = 1.5
    ttc_stopped_speed_mps: float = 5e-3
    max_overspeed_mps: float = 2.23
    comfort: ComfortBounds = field(default_factory=ComfortBounds)
    weights: Tuple[Tuple[str, float], ...] = (
        ("ego_progress", 5.0),
        ("time_to_collision_within_bound", 5.0),
        ("speed_limit_compliance", 4.0),
        ("ego_is_comfortable", 2.0),
    )

    def __post_init__(self) -> None:
        names = [name for name, _ in self.weights]
        if sorted(names) != sorted(WEIGHTED_METRICS):
            raise ValueError(f"weights must name exactly {WEIGHTED_METRICS}, got {names}")
        if any(w < 0 for _, w in self.weights) or sum(w for _, w in self.weights) <= 0:
            raise ValueError("weights must be non-negative and not all zero")
        if self.progress_reference not in PROGRESS_REFERENCES:
            raise ValueError(
                f"progress_reference must be one of {PROGRESS_REFERENCES}, got {self.progress_reference!r}"
            )


@dataclass(frozen=True)
class CandidateScores:
    """Per-candidate metric scores ``(C,)`` (keys of :data:`METRICS`), the total, and what the emergency stop needs.

    :param progress_m: ``(C,)`` progress along the route path over the horizon [m].
    :param time_to_at_fault_collision_s: ``(C,)`` first time an at-fault collision is more likely than not [s]
        (inf if never).
    """

    metrics: Dict[str, np.ndarray]
    total: np.ndarray
    progress_m: np.ndarray
    time_to_at_fault_collision_s: np.ndarray
    #: every time-to-collision violation as index arrays ``(candidate, step, agent, mode)`` (step 0 = now)
    ttc_events: Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] = field(
        default_factory=lambda: tuple(np.zeros(0, dtype=np.int64) for _ in range(4))
    )

    def table(self) -> Dict[str, list]:
        out = {name: self.metrics[name].round(4).tolist() for name in METRICS}
        out["total"] = self.total.round(4).tolist()
        return out


@lru_cache(maxsize=64)
def _savgol_operator(n: int, window: int, order: int, deriv: int, delta: float) -> np.ndarray:
    """The ``(n, n)`` matrix of scipy's ``savgol_filter`` (mode ``interp``) on length-``n`` signals: the filter is
    linear, so filtering the identity once gives it, and every later call is one matrix product."""
    window = min(window, n)
    if window <= order:
        return np.zeros((n, n)) if deriv else np.eye(n)
    with single_threaded_blas():  # cached for the process: its bits must not depend on the caller's BLAS threads
        operator = savgol_filter(np.eye(n), window_length=window, polyorder=order, deriv=deriv, delta=delta, axis=0)
    operator.setflags(write=False)
    return operator


def _savgol(values: np.ndarray, window: int, order: int, deriv: int = 0, delta: float = 1.0) -> np.ndarray:
    """``savgol_filter(values, window, order, deriv, delta, axis=-1)`` with nuPlan's shortening of the window."""
    return values @ _savgol_operator(values.shape[-1], window, order, deriv, float(delta)).T


def _center_gap2(center: np.ndarray, forecasts: AgentForecasts) -> np.ndarray:
    """Squared distance [m^2] between the ego's box centre ``(C, T+1, 2)`` and each agent's forecast position, per
    (candidate, step, agent, mode): ``(C, T+1, A, M)``."""
    t1 = center.shape[1]
    agent_xy = forecasts.pose[:, :, :t1, :2]  # (A, M, T+1, 2)
    dx = center[:, :, None, None, 0] - np.transpose(agent_xy[..., 0], (2, 0, 1))[None]
    dy = center[:, :, None, None, 1] - np.transpose(agent_xy[..., 1], (2, 0, 1))[None]
    return dx * dx + dy * dy


def _first_violation_fraction(events: Tuple[np.ndarray, ...], candidates: int, states: int) -> np.ndarray:
    """``(C,)``: each candidate's first rollout state that breaks the time-to-collision bound, as a fraction of the
    rollout's ``states`` (1 where none does), from the violation events (candidate, step, agent, mode)."""
    first = np.full(candidates, states, dtype=np.int64)
    np.minimum.at(first, events[0], events[1])
    return first / float(states)


class CandidateScorer:
    """Scores rollouts with nuPlan's metrics; see the module docstring."""

    def __init__(self, config: ScorerConfig = ScorerConfig(), vehicle: VehicleParameters = PACIFICA) -> None:
        self.config = config
        self.vehicle = vehicle

    def score(
        self,
        rollout: Rollout,
        forecasts: AgentForecasts,
        scoring_map: ScoringMap,
        reference_progress_m: Optional[float] = None,
        timings_ms: Optional[Dict[str, float]] = None,
        history: Optional[EgoHistory] = None,
        driven_steps: Optional[int] = None,
    ) -> CandidateScores:
        """Score every candidate of ``rollout``.

        :param reference_progress_m: progress [m] that ``ego_progress`` is normalised by (nuPlan: the expert's over the
            run); by default the best progress among the candidates that pass the multipliers.
        :param timings_ms: when given, the wall time [ms] of each metric group is added under the keys of
            :data:`METRIC_GROUPS`.
        :param history: the ego's executed states up to now (its last state is the rollouts' first): the last
            ``comfort_history_s`` of it go in front of each rollout for ``ego_is_comfortable``; None: the rollout alone.
        :param driven_steps: how many of ``history``'s steps before now the simulation drove (``Scene.iteration``);
            only those go in front of the rollouts: nuPlan's comfort metric judges the driven series from the
            simulation's first state, with its filters' edge there, never the log before it. None: any of them.
        """
        cfg = self.config
        dt = float(rollout.time_s[1] - rollout.time_s[0])
        steps = rollout.pose.shape[1] - 1
        if forecasts.num_steps < steps:
            raise ValueError(f"forecasts cover {forecasts.num_steps} steps, the rollout {steps}")
        pose = rollout.pose
        heading = pose[..., 2]
        center = self.vehicle.center_pose(pose)[..., :2]
        corners = box_corners(center, heading, self.vehicle.length_m, self.vehicle.width_m)  # (C, T+1, 4, 2)
        c = pose.shape[0]

        with timed(timings_ms, "metrics.areas"):
            areas = self._ego_areas(center, corners, heading, scoring_map)
        with timed(timings_ms, "metrics.collisions"):
            center_gap2 = _center_gap2(center, forecasts)  # shared with TTC
            collision, fault_time, fault_events = self._collisions(
                rollout, center, corners, forecasts, areas, center_gap2, dt
            )
            red = self._red_lights(corners, scoring_map, dt)
        with timed(timings_ms, "metrics.drivable"):
            drivable = self._drivable(areas, scoring_map)
        with timed(timings_ms, "metrics.lanes"):
            direction, speed_limit = self._lane_metrics(rollout, center, areas, scoring_map, dt)
        with timed(timings_ms, "metrics.ttc"):
            ttc, ttc_margin, ttc_events = self._ttc(
                rollout, center, corners, forecasts, areas, fault_events, center_gap2, dt
            )
        with timed(timings_ms, "metrics.comfort"):
            comfort = self._comfort(rollout, dt, history, driven_steps)
        with timed(timings_ms, "metrics.progress"):
            progress_m = self._progress(center, heading, scoring_map, areas["center_in"])

        collision_total = collision * np.where(np.isfinite(red), 0.0, 1.0)
        safe = (collision_total >= 1.0) & (drivable >= 1.0) & (direction >= 1.0)
        if cfg.ttc_margin_s > 0 and (safe & (ttc_margin >= 1.0)).any():
            ttc = ttc_margin
        elif cfg.ttc_graded_when_none_keeps and safe.any() and not (safe & (ttc >= 1.0)).any():
            ttc = np.maximum(ttc, _first_violation_fraction(ttc_events, c, pose.shape[1]))
        if reference_progress_m is not None:
            reference = float(reference_progress_m)
        else:
            yardstick = safe
            if cfg.progress_reference == "multipliers_and_ttc" and (safe & (ttc >= 1.0)).any():
                yardstick = safe & (ttc >= 1.0)
            reference = progress_m[yardstick].max() if yardstick.any() else progress_m.max()
        threshold = cfg.progress_threshold_m
        ratio = np.minimum(1.0, np.maximum(progress_m, threshold) / max(reference, threshold))
        ratio = np.where(progress_m < -threshold, 0.0, ratio)
        making_progress = (ratio >= cfg.making_progress_ratio).astype(np.float64)

        metrics = {
            "no_ego_at_fault_collisions": collision_total,
            "drivable_area_compliance": drivable,
            "driving_direction_compliance": direction,
            "ego_is_making_progress": making_progress,
            "ego_progress": ratio,
            "time_to_collision_within_bound": ttc,
            "speed_limit_compliance": speed_limit,
            "ego_is_comfortable": comfort,
        }
        weights = dict(cfg.weights)
        weighted = sum(weights[name] * metrics[name] for name in WEIGHTED_METRICS) / sum(weights.values())
        multiplier = np.prod([metrics[name] for name in MULTIPLICATIVE_METRICS], axis=0)
        total = multiplier * weighted
        time_to_fault = np.minimum(fault_time, red) if c else fault_time
        return CandidateScores(metrics, total, progress_m, time_to_fault, ttc_events)

    def progress_m(self, pose: np.ndarray, scoring_map: ScoringMap) -> np.ndarray:
        """Progress [m] along the route path of rear-axle pose sequences ``(C, T, 3)`` (their box centres)."""
        return self._progress(self.vehicle.center_pose(pose)[..., :2], pose[..., 2], scoring_map)

    # ------------------------------------------------------------------------------------------------ areas
    def _ego_areas(self, center, corners, heading, scoring_map: ScoringMap) -> Dict[str, np.ndarray]:
        """Per (candidate, step): lanes holding the centre, whether the box is in one lane or two connected ones, and
        whether the centre is on a lane connector (nuPlan's intersection test)."""
        c, t = center.shape[:2]
        e = scoring_map.num_lanes
        points = np.concatenate([center[:, :, None, :], corners], axis=2).reshape(-1, 2)
        inside = scoring_map.lanes_containing(points).reshape(c, t, 5, e)
        center_in = inside[:, :, 0]
        corner_in = inside[:, :, 1:]
        common = corner_in.all(axis=2).any(axis=-1)
        pairs = scoring_map.successor_pairs()
        if len(pairs):
            joint = corner_in[..., pairs[:, 0]] | corner_in[..., pairs[:, 1]]  # (C, T, 4, K)
            connected = joint.all(axis=2).any(axis=-1)
        else:
            connected = np.zeros((c, t), dtype=bool)
        in_connector = (
            (center_in & scoring_map.lanes.is_connector[None, None, :]).any(-1) if e else np.zeros((c, t), bool)
        )
        return {
            "points": points.reshape(c, t, 5, 2),
            "in_any_lane": inside.any(-1),
            "center_in": center_in,
            "in_one_lane": common | connected,
            "in_intersection": in_connector,
        }

    # ------------------------------------------------------------------------------------------- collisions
    def _agent_corners(self, forecasts: AgentForecasts, steps: int) -> np.ndarray:
        pose = forecasts.pose[:, :, : steps + 1]
        size = forecasts.size_m[:, None, None, :]
        return box_corners(pose[..., :2], pose[..., 2], size[..., 0], size[..., 1])  # (A, M, T+1, 4, 2)

    def _collisions(self, rollout, center, corners, forecasts: AgentForecasts, areas, center_gap2, dt):
        """Collision multiplier ``(C,)``, time of the first likely at-fault collision ``(C,)`` and the first-collision
        step per (candidate, agent, mode) ``(C, A, M)`` (``T + 1`` = never). ``center_gap2``: :func:`_center_gap2`."""
        cfg = self.config
        c, t1 = center.shape[:2]
        a, m = len(forecasts), forecasts.pose.shape[1]
        never = np.full((c, a, m), t1, dtype=np.int64)
        if a == 0 or c == 0:
            return np.ones(c), np.full(c, np.inf), never
        agent_pose = forecasts.pose[:, :, :t1]
        agent_corners = self._agent_corners(forecasts, t1 - 1)
        ego_radius = 0.5 * np.hypot(self.vehicle.length_m, self.vehicle.width_m)
        agent_radius = 0.5 * np.hypot(forecasts.size_m[:, 0], forecasts.size_m[:, 1])
        near = center_gap2 <= (ego_radius + agent_radius[None, None, :, None]) ** 2  # (C, T+1, A, M)
        ci, ti, ai, mi = np.nonzero(near)
        hit = polygons_overlap(corners[ci, ti], agent_corners[ai, mi, ti])
        overlap = np.zeros_like(near)
        overlap[ci[hit], ti[hit], ai[hit], mi[hit]] = True
        already = overlap[:, 0].copy()  # (C, A, M): overlapping now -> ignored (a copy: the next line clears [:, 0])
        overlap[:, 0] = False
        overlap &= ~already[:, None]
        any_hit = overlap.any(axis=1)
        first = np.where(any_hit, np.argmax(overlap, axis=1), t1)  # (C, A, M)
        cc, aa, mm = np.nonzero(any_hit)
        tt = first[cc, aa, mm]
        ego_speed = np.abs(rollout.speed_mps[cc, tt])
        agent_speed = forecasts.speed_mps[aa, mm, tt]
        static = forecasts.agent_type[aa] == AgentType.STATIC_OBJECT
        ego_stopped = ego_speed <= cfg.stopped_speed_mps
        agent_stopped = static | (agent_speed <= cfg.stopped_speed_mps)
        behind = relative_angle(rollout.pose[cc, tt], agent_pose[aa, mm, tt, :2]) > np.deg2rad(
            cfg.agent_behind_angle_deg
        )
        bumper = segment_as_polygon(corners[cc, tt, 0], corners[cc, tt, 3])
        front = polygons_overlap(bumper, agent_corners[aa, mm, tt])
        lateral_at_fault = ~areas["in_one_lane"][cc, tt]
        at_fault = ~ego_stopped & (agent_stopped | (~behind & (front | lateral_at_fault)))
        fault = np.zeros((c, a, m), dtype=bool)
        fault[cc[at_fault], aa[at_fault], mm[at_fault]] = True

        prob = forecasts.mode_weights()[None]  # (1, A, M)
        p_fault = np.minimum(1.0, (fault * prob).sum(-1))  # (C, A)
        kind = forecasts.agent_type
        score = np.ones(c)
        for members, threshold in (
            (kind == AgentType.VEHICLE, cfg.max_violation_vehicle),
            ((kind == AgentType.PEDESTRIAN) | (kind == AgentType.BICYCLE), cfg.max_violation_vru),
            (kind == AgentType.STATIC_OBJECT, cfg.max_violation_object),
        ):
            p = p_fault[:, members]
            if threshold == 0:
                score *= np.prod(1.0 - p, axis=1)
            else:
                score *= np.maximum(0.0, 1.0 - p.sum(axis=1) / (threshold + 1))

        fault_step = np.where(fault, first, t1)  # (C, A, M)
        grid = np.arange(t1)
        cumulative = ((fault_step[..., None] <= grid) * prob[..., None]).sum(axis=2)  # (C, A, T+1)
        likely = (cumulative >= 0.5).any(axis=1)  # (C, T+1)
        time_to_fault = np.where(likely.any(axis=1), np.argmax(likely, axis=1) * dt, np.inf)
        return score, time_to_fault, first

    def _red_lights(self, corners, scoring_map: ScoringMap, dt: float) -> np.ndarray:
        """Time [s] of the first overlap with a red-light box on the route ``(C,)`` (inf if none)."""
        c = corners.shape[0]
        boxes = scoring_map.red_light_corners
        if not self.config.red_lights_are_obstacles or len(boxes) == 0 or c == 0:
            return np.full(c, np.inf)
        hit = polygons_overlap(corners[:, :, None], boxes[None, None])  # (C, T+1, R)
        hit &= ~hit[:, :1]  # entered before now: not an obstacle any more
        hit[:, 0] = False
        any_hit = hit.any(axis=(1, 2))
        first = np.argmax(hit.any(axis=2), axis=1)
        return np.where(any_hit, first * dt, np.inf)

    # -------------------------------------------------------------------------------------------- map metrics
    def _drivable(self, areas, scoring_map: ScoringMap) -> np.ndarray:
        """Every corner within the tolerance of the drivable area. Corners inside a lane polygon are on it (lanes lie
        within nuPlan's drivable area); only the others are measured against the drivable-area polygons."""
        corners_in_lane = areas["in_any_lane"][:, :, 1:]
        c = corners_in_lane.shape[0]
        far = np.zeros(corners_in_lane.shape, dtype=bool)
        check = ~corners_in_lane
        if check.any():
            far[check] = scoring_map.outside_drivable(
                areas["points"][:, :, 1:][check], self.config.drivable_area_tolerance_m
            )
        return (~far.reshape(c, -1).any(axis=1)).astype(np.float64)

    def _assign_lanes(self, center, heading, center_in, scoring_map: ScoringMap) -> np.ndarray:
        """Lane of the ego centre per (candidate, step), -1 off the lanes: keep the previous lane while inside it,
        otherwise prefer its successors, then the best heading-aligned lane (nuPlan's route-consistent choice)."""
        c, t1, e = center_in.shape
        lane = np.full((c, t1), -1, dtype=np.int64)
        if e == 0:
            return lane
        succ = np.zeros((e, e), dtype=bool)
        pairs = scoring_map.successor_pairs()
        succ[pairs[:, 0], pairs[:, 1]] = True
        rows = np.arange(c)
        in_any_lane = center_in.any(axis=2)  # (C, T + 1)
        for k in range(t1):
            inside = center_in[:, k]
            previous = lane[:, k - 1] if k else np.full(c, -1)
            keep = (previous >= 0) & inside[rows, np.maximum(previous, 0)]
            chosen = np.where(keep, previous, -1)
            need = np.flatnonzero(~keep & in_any_lane[:, k])
            if len(need):
                ri, li = np.nonzero(inside[need])
                point_rows = need[ri]
                lane_heading = scoring_map.lane_heading_at(center[point_rows, k], li)
                misalign = np.abs(principal_value(lane_heading - heading[point_rows, k]))
                prev = previous[point_rows]
                is_successor = (prev >= 0) & succ[np.maximum(prev, 0), li]
                cost = misalign - 10.0 * is_successor
                order = np.lexsort((cost, point_rows))
                first_of_row = np.concatenate([[True], point_rows[order][1:] != point_rows[order][:-1]])
                chosen[point_rows[order][first_of_row]] = li[order][first_of_row]
            lane[:, k] = chosen
        return lane

    def _lane_metrics(self, rollout, center, areas, scoring_map: ScoringMap, dt) -> Tuple[np.ndarray, np.ndarray]:
        cfg = self.config
        c, t1 = center.shape[:2]
        lane = self._assign_lanes(center, rollout.pose[..., 2], areas["center_in"], scoring_map)
        s = scoring_map.arc_length_on_lanes(center.reshape(-1, 2), lane.reshape(-1)).reshape(c, t1)
        same = (lane[:, 1:] == lane[:, :-1]) & (lane[:, 1:] >= 0)
        step = np.concatenate([np.zeros((c, 1)), np.where(same, np.diff(s, axis=1), 0.0)], axis=1)
        n = int(round(cfg.driving_direction_window_s / dt))
        csum = np.concatenate([np.zeros((c, 1)), np.cumsum(step, axis=1)], axis=1)
        idx = np.arange(t1)
        window = csum[:, idx + 1] - csum[:, np.maximum(idx - n, 0)]
        worst_backwards = np.abs(np.minimum(window.min(axis=1), 0.0))
        direction = np.where(
            worst_backwards < cfg.driving_direction_compliance_m,
            1.0,
            np.where(worst_backwards < cfg.driving_direction_violation_m, 0.5, 0.0),
        )
        limit = np.where(
            lane >= 0, scoring_map.speed_limit_mps[np.maximum(lane, 0)] if scoring_map.num_lanes else np.nan, np.nan
        )
        over = np.where(np.isfinite(limit), np.maximum(np.abs(rollout.speed_mps) - np.nan_to_num(limit), 0.0), 0.0)
        duration = (t1 - 1) * dt
        loss = over.sum(axis=1) * dt / (max(cfg.max_overspeed_mps, 1e-3) * max(duration, dt))
        return direction, np.maximum(0.0, 1.0 - loss)

    def _progress(self, center, heading, scoring_map: ScoringMap, center_in: Optional[np.ndarray] = None) -> np.ndarray:
        """Progress [m] of centre sequences ``(C, T+1, 2)`` along the route path; with ``center_in`` ``(C, T+1, E)``
        and ``progress_on_route_only``, up to the last step before a candidate's centre first leaves the route's
        lanes (a candidate that starts off them is measured to its end)."""
        path = scoring_map.route_path
        if path is None:
            direction = np.array([np.cos(heading[0, 0]), np.sin(heading[0, 0])])
            return (center[:, -1] - center[:, 0]) @ direction
        c, t1 = center.shape[:2]
        end = np.full(c, t1 - 1)
        if self.config.progress_on_route_only and center_in is not None and scoring_map.num_lanes:
            off_route = ~(center_in & scoring_map.lanes.on_route[None, None, :]).any(-1)  # (C, T+1)
            leaves = off_route.any(axis=1) & ~off_route[:, 0]
            end = np.where(leaves, np.argmax(off_route, axis=1) - 1, end)
        s, _ = path.project(np.concatenate([center[:, 0], center[np.arange(c), end]]))
        return s[c:] - s[:c]

    # ---------------------------------------------------------------------------------------------------- TTC
    def _ttc(
        self, rollout, center, corners, forecasts: AgentForecasts, areas, first_collision, center_gap2, dt
    ) -> Tuple[np.ndarray, np.ndarray, Tuple[np.ndarray, ...]]:
        """The TTC score ``(C,)`` with nuPlan's bound and with the margin added, and the violations of nuPlan's bound
        as index arrays (candidate, step, agent, mode)."""
        cfg = self.config
        c, t1 = center.shape[:2]
        a, m = len(forecasts), forecasts.pose.shape[1]
        events = tuple(np.zeros(0, dtype=np.int64) for _ in range(4))
        if a == 0 or c == 0:
            return np.ones(c), np.ones(c), events
        longest = cfg.ttc_bound_s + max(cfg.ttc_margin_s, 0.0)
        taus = np.arange(1, int(np.ceil(longest / cfg.ttc_step_s))) * cfg.ttc_step_s
        taus = taus[taus < longest]
        ego_speed = np.abs(rollout.speed_mps)
        agent_pose = np.transpose(forecasts.pose[:, :, :t1], (2, 0, 1, 3))  # (T+1, A, M, 3)
        agent_speed = np.transpose(forecasts.speed_mps[:, :, :t1], (2, 0, 1))
        reach = 0.5 * np.hypot(self.vehicle.length_m, self.vehicle.width_m) + 0.5 * np.hypot(
            forecasts.size_m[:, 0], forecasts.size_m[:, 1]
        )
        horizon = taus[-1] if len(taus) else 0.0
        ego_heading = rollout.pose[..., 2]  # (C, T+1)
        ego_vx, ego_vy = ego_speed * np.cos(ego_heading), ego_speed * np.sin(ego_heading)
        agent_heading = agent_pose[..., 2]  # (T+1, A, M)
        agent_vx, agent_vy = agent_speed * np.cos(agent_heading), agent_speed * np.sin(agent_heading)
        closing_x = ego_vx[:, :, None, None] - agent_vx[None]  # (C, T+1, A, M) closing velocity [m/s]
        closing_y = ego_vy[:, :, None, None] - agent_vy[None]
        # The bounding circles can meet within the horizon only where the centres are no farther apart than the
        # reach plus what the closing speed covers in it (traffic along the ego's lane at its speed never is).
        bound = reach[None, None, :, None] + horizon * np.sqrt(closing_x**2 + closing_y**2) + 1e-6
        moving = ego_speed >= cfg.ttc_stopped_speed_mps
        not_collided = np.arange(t1)[None, :, None, None] < first_collision[:, None]  # (C, T+1, A, M)
        ci, ti, ai, mi = np.nonzero((center_gap2 <= bound**2) & moving[:, :, None, None] & not_collided)
        violation = np.zeros((c, a, m), dtype=bool)  # within nuPlan's bound
        violation_margin = np.zeros((c, a, m), dtype=bool)  # within the bound plus the margin
        if len(ci) and len(taus):
            angle = relative_angle(rollout.pose[ci, ti], agent_pose[ti, ai, mi, :2])
            ahead = angle < np.deg2rad(cfg.agent_ahead_angle_deg)
            open_area = ~areas["in_one_lane"][ci, ti] | areas["in_intersection"][ci, ti]
            relevant = ahead | (open_area & (angle <= np.deg2rad(cfg.agent_behind_angle_deg)))
            ci, ti, ai, mi = ci[relevant], ti[relevant], ai[relevant], mi[relevant]
            ego_velocity = np.stack([ego_vx[ci, ti], ego_vy[ci, ti]], -1)  # (N, 2)
            agent_velocity = np.stack([agent_vx[ti, ai, mi], agent_vy[ti, ai, mi]], -1)
            pair_heading = agent_heading[ti, ai, mi]
            # Bounding-circle test at every projection time, SAT only where the circles meet.
            relative = center[ci, ti] - agent_pose[ti, ai, mi, :2]  # (N, 2)
            closing = np.stack([closing_x[ci, ti, ai, mi], closing_y[ci, ti, ai, mi]], -1)  # (N, 2)
            moved_x = relative[:, None, 0] + taus[None, :] * closing[:, None, 0]  # (N, K) relative position [m]
            moved_y = relative[:, None, 1] + taus[None, :] * closing[:, None, 1]
            ni, ki = np.nonzero(moved_x * moved_x + moved_y * moved_y <= reach[ai][:, None] ** 2)
            if len(ni):
                # the boxes only translate over the projection times: a pair apart along one of the ego's own
                # axes (a car beside it in the next lane) cannot overlap; only the rest take the full test
                pair_ego_heading = rollout.pose[ci[ni], ti[ni], 2]
                apart = apart_along_first_axes(
                    np.stack([-moved_x[ni, ki], -moved_y[ni, ki]], -1),
                    pair_ego_heading,
                    self.vehicle.length_m,
                    self.vehicle.width_m,
                    pair_heading[ni],
                    forecasts.size_m[ai[ni], 0],
                    forecasts.size_m[ai[ni], 1],
                )
                ni, ki = ni[~apart], ki[~apart]
            if len(ni):
                agent_box = box_corners(
                    agent_pose[ti[ni], ai[ni], mi[ni], :2],
                    pair_heading[ni],
                    forecasts.size_m[ai[ni], 0],
                    forecasts.size_m[ai[ni], 1],
                )
                tau = taus[ki][:, None, None]
                hit = polygons_overlap(
                    corners[ci[ni], ti[ni]] + tau * ego_velocity[ni][:, None, :],
                    agent_box + tau * agent_velocity[ni][:, None, :],
                )
                violation_margin[ci[ni][hit], ai[ni][hit], mi[ni][hit]] = True
                within = hit & (taus[ki] < cfg.ttc_bound_s)
                violation[ci[ni][within], ai[ni][within], mi[ni][within]] = True
                events = (ci[ni][within], ti[ni][within], ai[ni][within], mi[ni][within])
        weights = forecasts.mode_weights()[None]
        p = np.minimum(1.0, (violation * weights).sum(-1))  # (C, A)
        p_margin = np.minimum(1.0, (violation_margin * weights).sum(-1))
        return np.prod(1.0 - p, axis=1), np.prod(1.0 - p_margin, axis=1), events

    # ------------------------------------------------------------------------------------------------ comfort
    def _comfort(
        self, rollout: Rollout, dt: float, history: Optional[EgoHistory] = None, driven_steps: Optional[int] = None
    ) -> np.ndarray:
        d = self.vehicle.rear_axle_to_center_m
        lon = rollout.acceleration_mps2 + d * (rollout.yaw_rate_rps**2 + rollout.yaw_acceleration_rps2)
        heading = np.unwrap(rollout.pose[..., 2], axis=-1)
        past_lon, past_heading = self._comfort_history(history, dt, driven_steps)
        judged_from = 0
        if len(past_lon):
            c = lon.shape[0]
            lon = np.concatenate([np.broadcast_to(past_lon, (c, len(past_lon))), lon], axis=-1)
            # the executed headings relative to now, continued by each rollout's
            heading = np.concatenate(
                [np.broadcast_to(past_heading, (c, len(past_heading))) + heading[:, :1], heading], -1
            )
            judged_from = max(0, len(past_lon) - COMFORT_JUDGED_HISTORY_STEPS)
        return self._comfortable(lon, heading, dt, judged_from)

    def _comfort_history(
        self, history: Optional[EgoHistory], dt: float, driven_steps: Optional[int] = None
    ) -> Tuple[np.ndarray, np.ndarray]:
        """The executed longitudinal centre acceleration [m/s^2] and unwrapped heading relative to now [rad] of the last
        ``comfort_history_s`` before now (now excluded), on the rollouts' step; empty without a usable history (one
        whose step is not ``dt`` or that holds non-finite values)."""
        steps = int(round(self.config.comfort_history_s / dt))
        if driven_steps is not None:
            steps = min(steps, int(driven_steps))
        empty = (np.zeros(0), np.zeros(0))
        if history is None or steps <= 0 or len(history.time_s) < 3:
            return empty
        time_s = history.time_s[-(steps + 1) :]
        if not np.allclose(np.diff(time_s), dt, atol=1e-3):
            return empty
        heading = np.unwrap(history.pose[-len(time_s) :, 2])
        accel = history.acceleration_body[-len(time_s) :, 0]
        if not (np.isfinite(heading).all() and np.isfinite(accel).all()):
            return empty
        yaw_rate = np.gradient(heading, dt)
        yaw_accel = np.gradient(yaw_rate, dt)
        lon = accel + self.vehicle.rear_axle_to_center_m * (yaw_rate**2 + yaw_accel)
        return lon[:-1], heading[:-1] - heading[-1]

    def _comfortable(self, lon: np.ndarray, heading: np.ndarray, dt: float, judged_from: int) -> np.ndarray:
        """nuPlan's comfort bounds on the filtered ``(C, N)`` signals, judged from sample ``judged_from`` on."""
        bounds = self.config.comfort
        lat = np.zeros_like(lon)  # nuPlan's rear-axle lateral acceleration is 0 for the kinematic bicycle
        lon_filtered = _savgol(lon, 8, 2)
        lon_f = lon_filtered[:, judged_from:]
        lat_f = _savgol(lat, 8, 2)[:, judged_from:]
        magnitude_f = _savgol(np.hypot(lon, lat), 8, 2)
        jerk = _savgol(magnitude_f, 15, 2, deriv=1, delta=dt)[:, judged_from:]
        lon_jerk = _savgol(lon_filtered, 15, 2, deriv=1, delta=dt)[:, judged_from:]
        yaw_rate = _savgol(heading, 5, 2, deriv=1, delta=dt)[:, judged_from:]
        yaw_accel = _savgol(heading, 5, 3, deriv=2, delta=dt)[:, judged_from:]
        ok = (
            (lon_f >= bounds.min_lon_accel_mps2).all(-1)
            & (lon_f <= bounds.max_lon_accel_mps2).all(-1)
            & (np.abs(lat_f) < bounds.max_abs_lat_accel_mps2).all(-1)
            & (np.abs(jerk) <= bounds.max_abs_jerk_mps3).all(-1)
            & (np.abs(lon_jerk) <= bounds.max_abs_lon_jerk_mps3).all(-1)
            & (np.abs(yaw_rate) <= bounds.max_abs_yaw_rate_rps).all(-1)
            & (np.abs(yaw_accel) <= bounds.max_abs_yaw_accel_rps2).all(-1)
        )
        return ok.astype(np.float64)
