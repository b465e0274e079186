"""A pedestrian waiting at a crosswalk may step out: a hypothesis the hedged forecasts add (global frame).

A pedestrian who stands at the kerb of a crosswalk that the route crosses, facing the road, gives no forecast a
reason to move: the model's mode and constant velocity both keep it standing, so the ego drives on at speed and,
when it does step out, brakes late and hard or passes in front of it within the time-to-collision bound (Synth14's
``waiting_for_pedestrian_to_cross``, docs/results.md). A driver approaching such a crosswalk slows down so that it
could still stop. :func:`with_crossing_hypotheses` gives each such pedestrian one more mode, walking across the route
path from now on at ``walking_speed_mps``; the hedged forecasts are taken worst case, so a candidate must be safe
against it, and the yielding proposal (:mod:`nuplan_te_planner.scoring.proposals`) stops in front of it.

A pedestrian gets the hypothesis when all of these hold (vectorised over pedestrians and crosswalks):

* it is present, standing (slower than ``standing_speed_mps``), within ``kerb_distance_m`` of a crosswalk that the
  route path crosses ahead of the ego, at most ``max_lateral_offset_m`` from the route path and ahead of the ego's
  front bumper along it;
* it faces the route path (heading within ``max_heading_offset_deg`` of the direction across to it): one who has
  just crossed stands facing away, and is not sent back;
* the ego can still stop before it braking at ``comfortable_deceleration_mps2`` and keeping the time-to-collision
  bound (:func:`stopping_distance_m`): a pedestrian does not step out in front of a car that could not stop, and
  the ego does not brake hard for one it is already passing;
* the route's lane there has no green light (pedestrians at a signalised crossing wait for their own signal);
* the ego has not already waited for it: where the ego has stood still (slower than ``ego_standing_speed_mps``) for
  ``ego_waited_s`` of its history, the pedestrians standing there are taken to let it pass, so a pedestrian who
  never crosses cannot hold the ego forever.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely

from nuplan_te_planner.angles import wrap_angle
from nuplan_te_planner.control import PACIFICA, VehicleParameters
from nuplan_te_planner.scene import AgentType, Scene, TrafficLightStatus
from nuplan_te_planner.scoring.forecasts import AgentForecasts, with_hypothesis_mode
from nuplan_te_planner.scoring.scene_map import ReferencePath


@dataclass(frozen=True)
class CrossingConfig:
    """When a standing pedestrian is thought to step out, and how it walks (SI units)."""

    walking_speed_mps: float = 1.4
    standing_speed_mps: float = 0.5
    kerb_distance_m: float = 1.5
    max_lateral_offset_m: float = 10.0
    max_heading_offset_deg: float = 60.0
    comfortable_deceleration_mps2: float = 2.5
    #: While it brakes the ego keeps this time-to-collision bound to the place it stops short of (the planner's
    #: 0.95 s + 0.55 s margin, :data:`nuplan_te_planner.planner.PLANNER_SCORER`).
    time_to_collision_s: float = 1.5
    ego_standing_speed_mps: float = 0.2
    ego_waited_s: float = 0.5

    def __post_init__(self) -> None:
        for name in ("walking_speed_mps", "comfortable_deceleration_mps2", "kerb_distance_m", "max_lateral_offset_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"CrossingConfig.{name} must be positive, got {getattr(self, name)}")


def stopping_distance_m(speed_mps: float, deceleration_mps2: float, time_to_collision_s: float) -> float:
    """The distance [m] in which a car at ``speed_mps`` stops, braking at ``deceleration_mps2``, without its
    constant-velocity projection over ``time_to_collision_s`` ever reaching the place it stops at: it brakes down to
    the speed that covers the rest in that time (``deceleration x time``), then keeps that projection."""
    speed = max(float(speed_mps), 0.0)
    slow = min(speed, deceleration_mps2 * time_to_collision_s)
    return (speed**2 - slow**2) / (2.0 * deceleration_mps2) + slow * time_to_collision_s


def ego_has_waited(scene: Scene, standing_speed_mps: float, waited_s: float) -> bool:
    """Whether the ego has stood still (speed below ``standing_speed_mps``) for at least ``waited_s`` of its history
    (0.1 s steps or whatever the history's are)."""
    ego = scene.ego
    if len(ego.time_s) < 2:
        return False
    standing = np.abs(ego.velocity_body[:, 0]) < standing_speed_mps
    dt = np.diff(ego.time_s)
    return float(np.sum(dt[standing[1:]])) >= waited_s - 1e-9


def crossing_pedestrians(
    scene: Scene,
    forecasts: AgentForecasts,
    path: ReferencePath,
    config: CrossingConfig = CrossingConfig(),
    vehicle: VehicleParameters = PACIFICA,
) -> np.ndarray:
    """``(A,)`` bool: the forecast rows that get the stepping-out hypothesis (the module's rules)."""
    eligible = np.zeros(len(forecasts), dtype=bool)
    crosswalks = scene.map.crosswalks
    if len(forecasts) == 0 or len(crosswalks) == 0 or ego_has_waited(
        scene, config.ego_standing_speed_mps, config.ego_waited_s
    ):
        return eligible
    now = forecasts.pose[:, 0, 0]  # (A, 3)
    candidate = (forecasts.agent_type == AgentType.PEDESTRIAN) & (
        forecasts.speed_mps[:, 0, 0] < config.standing_speed_mps
    )
    if not candidate.any():
        return eligible
    ego = scene.ego.current_pose
    s_ego = float(path.project(ego[None, :2])[0][0])
    front_m = s_ego + vehicle.front_length_m
    speed = max(float(scene.ego.velocity_body[-1, 0]), 0.0)
    stopping_m = stopping_distance_m(speed, config.comfortable_deceleration_mps2, config.time_to_collision_s)

    rows = np.flatnonzero(candidate)
    s_p, d_p = path.project(now[rows, :2])
    ahead = np.isfinite(s_p) & (s_p > front_m + stopping_m) & (s_p < path.length_m)
    ahead &= np.abs(d_p) <= config.max_lateral_offset_m
    # Facing the path: the direction across to it is the path's normal, pointing from the pedestrian's side.
    _, path_heading = path.sample(np.where(np.isfinite(s_p), s_p, 0.0))
    across = path_heading - np.sign(d_p) * (np.pi / 2.0)
    facing = np.abs(wrap_angle(now[rows, 2] - across)) <= np.deg2rad(config.max_heading_offset_deg)
    keep = ahead & facing
    if not keep.any():
        return eligible
    rows, s_p = rows[keep], s_p[keep]

    # Near a crosswalk that the route path crosses ahead of the ego.
    rings = [crosswalks.element(i) for i in range(len(crosswalks))]
    polygons = shapely.polygons([ring for ring in rings if len(ring) >= 3])
    if len(polygons) == 0:
        return eligible
    on_route = shapely.intersects(polygons, path.line)
    if not on_route.any():
        return eligible
    points = shapely.points(now[rows, :2])
    near = (shapely.distance(points[:, None], polygons[on_route][None, :]) <= config.kerb_distance_m).any(axis=1)

    # No green light on the route's lane there.
    nearest = np.clip(np.searchsorted(path.arc_m, s_p), 0, len(path.arc_m) - 1)
    lights = scene.map.lanes.traffic_light[path.lane_index[nearest]] if len(scene.map.lanes) else np.zeros(0)
    green = lights == TrafficLightStatus.GREEN if len(lights) else np.zeros(len(rows), dtype=bool)
    eligible[rows[near & ~green]] = True
    return eligible


def with_crossing_hypotheses(
    scene: Scene,
    forecasts: AgentForecasts,
    path: ReferencePath,
    dt: float,
    config: CrossingConfig = CrossingConfig(),
    vehicle: VehicleParameters = PACIFICA,
) -> AgentForecasts:
    """``forecasts`` with one more mode, worst case: the pedestrians of :func:`crossing_pedestrians` walk across the
    route path from now at ``walking_speed_mps`` (straight on, perpendicular to the path where they stand); every
    other agent repeats its most probable mode. Unchanged when no pedestrian qualifies or the forecasts are not
    worst case (their modes are alternatives with probabilities; a hypothesis has none)."""
    if not forecasts.worst_case:
        return forecasts
    eligible = crossing_pedestrians(scene, forecasts, path, config, vehicle)
    if not eligible.any():
        return forecasts
    rows = np.flatnonzero(eligible)
    now = forecasts.pose[rows, 0, 0]
    s_p, d_p = path.project(now[:, :2])
    _, path_heading = path.sample(s_p)
    direction = path_heading - np.sign(d_p) * (np.pi / 2.0)
    t = np.arange(forecasts.num_steps + 1) * dt
    unit = np.stack([np.cos(direction), np.sin(direction)], -1)  # (E, 2)
    walk_xy = now[:, None, :2] + config.walking_speed_mps * t[None, :, None] * unit[:, None, :]
    walk = np.concatenate([walk_xy, np.repeat(direction[:, None, None], len(t), axis=1)], -1)

    return with_hypothesis_mode(forecasts, rows, walk, np.full(walk.shape[:2], config.walking_speed_mps))
