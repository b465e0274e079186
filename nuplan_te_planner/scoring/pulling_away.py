"""A vehicle that is pulling away keeps accelerating: a hypothesis the hedged forecasts add (global frame).

A car that starts from a stop line or a queue is slow now and fast in a few seconds. Constant velocity, at the
speed it has now, keeps it creeping (1 m/s: 4 m in 4 s), and a model that has learned mostly steady traffic agrees,
so the ego takes the gap in front of it and, one step later, finds the car there (Synth14 tuning seed 33 of
``starting_left_turn``: the cross traffic pulls away from its stop line at 1.5 m/s^2 while the ego turns left
behind the oncoming car; from then on every candidate collides, the ego stops in its path and is hit).
:func:`with_pulling_away_hypotheses` gives each vehicle (or cyclist) slower than ``max_start_speed_mps`` whose speed
rose by at least ``min_acceleration_mps2`` over the last ``window_s`` one more mode: straight on along its heading,
keeping that acceleration (at most ``max_acceleration_mps2``) up to ``max_speed_mps``. The hedged forecasts are
taken worst case, so a candidate must be safe against it as well as against the model's mode and constant velocity.

A car that stands at its line does not show that it is about to go: where it waits for a gap in other traffic it
goes the moment the gap opens, and that is the gap an ego turning left takes too (tuning seed 34 of
``starting_left_turn``: the cross traffic stands at its line for 0.5 s while the oncoming car passes and pulls away
as the ego, creeping, enters the junction; the measured acceleration reaches the threshold 0.3-0.5 s too late).
With :class:`JunctionEntryConfig` a vehicle or cyclist gets the same straight-on mode, at an assumed
``acceleration_mps2``, when all of these hold (vectorised over agents):

* it is slower than ``standing_speed_mps`` and lies in a lane (polygon) whose direction is within
  ``max_lane_heading_offset_deg`` of its heading (not parked beside the road or in a car park);
* its straight-on line meets the route path within ``reach_m`` of its centre, at a crossing angle of at least
  ``min_crossing_angle_deg`` (not a car ahead in the ego's lane or beside it), where the route's lane is a lane
  connector (inside a junction) without a green light (cross traffic then has a red one);
* the crossing lies ahead of the ego's front bumper by more than the distance the ego needs to stop braking at
  ``comfortable_deceleration_mps2`` while keeping the time-to-collision bound
  (:func:`~nuplan_te_planner.scoring.crossings.stopping_distance_m`), and at most ``max_ahead_m``: once the ego
  cannot stop short of it, the hypothesis would only brake it in the middle of the junction;
* neither its lane nor a successor of it has a red light (a car that waits at red does not go);
* the ego has not already waited: where it has stood still for ``ego_waited_s`` of its history, the standing
  vehicles are taken to let it pass (a car that never goes, one that yields to the ego or is parked in a lane,
  cannot hold it forever; once such a car does go, the measured acceleration gives it the hypothesis again).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np
import shapely

from nuplan_te_planner.angles import wrap_angle
from nuplan_te_planner.control import PACIFICA, VehicleParameters
from nuplan_te_planner.scene import AgentType, Scene, TrafficLightStatus
from nuplan_te_planner.scoring.crossings import ego_has_waited, stopping_distance_m
from nuplan_te_planner.scoring.forecasts import AgentForecasts, with_hypothesis_mode
from nuplan_te_planner.scoring.scene_map import ScoringMap


@dataclass(frozen=True)
class JunctionEntryConfig:
    """When a vehicle standing at a junction entry is thought to pull away across the route (the module's rules;
    SI units)."""

    standing_speed_mps: float = 1.0
    #: The pull-away assumed for it: Synth14's traffic leaves its line at about 1.5 m/s^2, people at 1-2.5.
    acceleration_mps2: float = 2.0
    reach_m: float = 20.0
    min_crossing_angle_deg: float = 30.0
    max_lane_heading_offset_deg: float = 45.0
    max_ahead_m: float = 50.0
    comfortable_deceleration_mps2: float = 2.5
    #: While it brakes the ego keeps this time-to-collision bound (the planner's 0.95 s + 0.55 s margin).
    time_to_collision_s: float = 1.5
    ego_standing_speed_mps: float = 0.2
    #: At most the scene's history (2 s).
    ego_waited_s: float = 1.5

    def __post_init__(self) -> None:
        names = ("standing_speed_mps", "acceleration_mps2", "reach_m", "max_ahead_m", "comfortable_deceleration_mps2")
        for name in names:
            if not getattr(self, name) > 0:
                raise ValueError(f"JunctionEntryConfig.{name} must be positive, got {getattr(self, name)}")
        if not 0.0 <= self.min_crossing_angle_deg < 90.0:
            angle = self.min_crossing_angle_deg
            raise ValueError(f"JunctionEntryConfig.min_crossing_angle_deg must be in [0, 90), got {angle}")


@dataclass(frozen=True)
class PullingAwayConfig:
    """When an agent is taken to keep accelerating, and how (SI units)."""

    #: The speed change is measured over this much of the history [s] (both ends observed).
    window_s: float = 0.5
    min_acceleration_mps2: float = 0.5
    max_acceleration_mps2: float = 2.5
    #: Only agents slower than this now: pulling away from a standstill or a crawl. At speed a tracked velocity's
    #: noise reads as accelerations of several m/s^2 (recorded nuScenes tracks: 3-8 m/s^2 at 8-11 m/s); with a
    #: hypothesis for every such agent the ego ran into an at-fault collision in nuScenes scene-0553 (68.75 -> 0).
    max_start_speed_mps: float = 5.0
    max_speed_mps: float = 15.0
    #: Vehicles standing at a junction entry across the route pull away too (None: only those that accelerate).
    junction_entry: Optional[JunctionEntryConfig] = field(default_factory=JunctionEntryConfig)

    def __post_init__(self) -> None:
        names = ("window_s", "min_acceleration_mps2", "max_acceleration_mps2", "max_start_speed_mps", "max_speed_mps")
        for name in names:
            if not getattr(self, name) > 0:
                raise ValueError(f"PullingAwayConfig.{name} must be positive, got {getattr(self, name)}")


def observed_acceleration_mps2(scene: Scene, tokens, window_s: float) -> np.ndarray:
    """``(A,)`` the speed change per second of each agent named in ``tokens`` over the last ``window_s`` of the
    scene's history (NaN where it is not observed at both ends or the history is shorter)."""
    agents = scene.agents
    out = np.full(len(tokens), np.nan)
    time_s = scene.ego.time_s
    if len(time_s) < 2 or len(tokens) == 0 or len(agents) == 0:
        return out
    back = int(np.searchsorted(time_s, time_s[-1] - window_s + 1e-6)) - 1
    if back < 0:
        return out
    span = float(time_s[-1] - time_s[back])
    names = np.asarray(agents.track_tokens, dtype=str)
    wanted = np.asarray(tokens, dtype=str)
    order = np.argsort(names)
    at = np.minimum(np.searchsorted(names, wanted, sorter=order), len(names) - 1)
    rows = order[at]
    known = names[rows] == wanted
    columns = rows[known]
    observed = agents.observed[-1, columns] & agents.observed[back, columns]
    speed_now = np.linalg.norm(agents.velocity[-1, columns], axis=-1)
    speed_then = np.linalg.norm(agents.velocity[back, columns], axis=-1)
    change = np.where(observed, (speed_now - speed_then) / span, np.nan)
    out[np.flatnonzero(known)] = change
    return out


def standing_at_junction_entries(
    scene: Scene,
    forecasts: AgentForecasts,
    scoring_map: ScoringMap,
    config: JunctionEntryConfig = JunctionEntryConfig(),
    vehicle: VehicleParameters = PACIFICA,
) -> np.ndarray:
    """``(A,)`` bool: the forecast rows of vehicles and cyclists standing at a junction entry whose straight-on line
    crosses the route path ahead (the module's rules)."""
    eligible = np.zeros(len(forecasts), dtype=bool)
    path = scoring_map.route_path
    if len(forecasts) == 0 or path is None or scoring_map.num_lanes == 0:
        return eligible
    if ego_has_waited(scene, config.ego_standing_speed_mps, config.ego_waited_s):
        return eligible
    drives = np.isin(forecasts.agent_type, (AgentType.VEHICLE, AgentType.BICYCLE))
    rows = np.flatnonzero(drives & (forecasts.speed_mps[:, 0, 0] < config.standing_speed_mps))
    if len(rows) == 0:
        return eligible
    now = forecasts.pose[rows, 0, 0]  # (C, 3)

    # In a lane that runs its way, whose lights (its own or a successor's) are not red.
    lanes = scoring_map.lanes
    inside = scoring_map.lanes_containing(now[:, :2])  # (C, E)
    row_of, lane_of = np.nonzero(inside)
    lane_heading = scoring_map.lane_heading_at(now[row_of, :2], lane_of)
    aligned = np.abs(wrap_angle(lane_heading - now[row_of, 2])) <= np.deg2rad(config.max_lane_heading_offset_deg)
    red = lanes.traffic_light == TrafficLightStatus.RED
    pairs = scoring_map.successor_pairs()
    red_ahead = red.copy()
    if len(pairs):
        np.logical_or.at(red_ahead, pairs[:, 0], red[pairs[:, 1]])
    in_lane = np.zeros(len(rows), dtype=bool)
    in_lane[row_of[aligned]] = True
    at_red = np.zeros(len(rows), dtype=bool)
    at_red[row_of[aligned & red_ahead[lane_of]]] = True
    keep = in_lane & ~at_red
    if not keep.any():
        return eligible
    rows, now = rows[keep], now[keep]

    # Its straight-on line meets the route path: the nearest crossing along the line.
    unit = np.stack([np.cos(now[:, 2]), np.sin(now[:, 2])], -1)
    rays = shapely.linestrings(np.stack([now[:, :2], now[:, :2] + config.reach_m * unit], 1))
    crossings = shapely.intersection(rays, path.line)
    points, owner = shapely.get_coordinates(crossings, return_index=True)
    if len(points) == 0:
        return eligible
    along = ((points - now[owner, :2]) * unit[owner]).sum(-1)
    order = np.lexsort((along, owner))
    pick, first_of = np.unique(owner[order], return_index=True)
    at = order[first_of]
    s_cross, _ = path.project(points[at])
    _, path_heading = path.sample(s_cross)
    angle = np.abs(wrap_angle(now[pick, 2] - path_heading))
    crossing = (angle >= np.deg2rad(config.min_crossing_angle_deg)) & (
        angle <= np.pi - np.deg2rad(config.min_crossing_angle_deg)
    )

    # Inside a junction ahead, where the ego can still stop short of it, without a green light for the ego.
    nearest = np.clip(np.searchsorted(path.arc_m, s_cross), 0, len(path.arc_m) - 1)
    lane_there = path.lane_index[nearest]
    junction = lanes.is_connector[lane_there] & (lanes.traffic_light[lane_there] != TrafficLightStatus.GREEN)
    s_ego = float(path.project(scene.ego.current_pose[None, :2])[0][0])
    speed = max(float(scene.ego.velocity_body[-1, 0]), 0.0)
    stopping_m = stopping_distance_m(speed, config.comfortable_deceleration_mps2, config.time_to_collision_s)
    ahead_m = s_cross - (s_ego + vehicle.front_length_m)
    reachable = (ahead_m > stopping_m) & (ahead_m <= config.max_ahead_m)
    eligible[rows[pick[crossing & junction & reachable]]] = True
    return eligible


def with_pulling_away_hypotheses(
    scene: Scene,
    forecasts: AgentForecasts,
    dt: float,
    config: PullingAwayConfig = PullingAwayConfig(),
    scoring_map: Optional[ScoringMap] = None,
    vehicle: VehicleParameters = PACIFICA,
) -> AgentForecasts:
    """``forecasts`` with one more mode, worst case, for the vehicles and cyclists that are pulling away (the
    module's rules): straight on at their current heading, accelerating as observed (or, standing at a junction
    entry, at the assumed rate), capped; every other agent repeats its most probable mode. Unchanged where none
    qualifies or the forecasts are not worst case. Without ``scoring_map`` (its lanes and route path) only the
    accelerating ones qualify."""
    if not forecasts.worst_case or len(forecasts) == 0:
        return forecasts
    drives = np.isin(forecasts.agent_type, (AgentType.VEHICLE, AgentType.BICYCLE))
    acceleration = observed_acceleration_mps2(scene, forecasts.track_tokens, config.window_s)
    speed_now = forecasts.speed_mps[:, 0, 0]
    pulling = drives & np.isfinite(acceleration) & (acceleration >= config.min_acceleration_mps2)
    pulling &= speed_now < min(config.max_start_speed_mps, config.max_speed_mps)
    accel_all = np.where(pulling, np.minimum(np.nan_to_num(acceleration), config.max_acceleration_mps2), 0.0)
    if config.junction_entry is not None and scoring_map is not None:
        standing = standing_at_junction_entries(scene, forecasts, scoring_map, config.junction_entry, vehicle)
        standing &= speed_now < config.max_speed_mps
        accel_all = np.where(standing, np.maximum(accel_all, config.junction_entry.acceleration_mps2), accel_all)
        pulling |= standing
    if not pulling.any():
        return forecasts
    rows = np.flatnonzero(pulling)
    accel = accel_all[rows]
    v0 = speed_now[rows]
    t = np.arange(forecasts.num_steps + 1) * dt
    # speed rises linearly to the cap, then stays; distance is its integral
    t_cap = (config.max_speed_mps - v0) / accel  # (E,) > 0
    tt = np.minimum(t[None, :], t_cap[:, None])
    distance = v0[:, None] * tt + 0.5 * accel[:, None] * tt**2 + config.max_speed_mps * (t[None, :] - tt)
    speed = np.minimum(v0[:, None] + accel[:, None] * t[None, :], config.max_speed_mps)
    now = forecasts.pose[rows, 0, 0]  # (E, 3)
    unit = np.stack([np.cos(now[:, 2]), np.sin(now[:, 2])], -1)
    xy = now[:, None, :2] + distance[..., None] * unit[:, None, :]
    pose = np.concatenate([xy, np.repeat(now[:, None, 2:3], len(t), axis=1)], -1)
    return with_hypothesis_mode(forecasts, rows, pose, speed)
