"""Scenario windows cut from a :class:`~.log.RecordedLog`: the same :class:`~nuplan_te_planner.scenarios.scenario.
Scenario` type Synth14 generates, so both runners, the renderer and the training exporter take them as they are.

A window is ``past`` steps of history (3 s where the log has them, at least 2.2 s: what a Scene and nuPlan's history
buffer read), the simulated ``duration`` and the expert's ``future`` after it (8 s where the log has them, at least
0.5 s; nuPlan's open-loop metrics compare at 3, 5 and 8 s, and a shorter future is compared over the part that
exists, the missing seconds holding the last compared error). Real logs are
shorter than nuPlan's 15 s scenarios (nuScenes and Waymo 20 s, the NGSIM scenarios 1-17 s), so the duration comes
first: up to :attr:`WindowConfig.preferred_duration_steps`, then the future, then up to 15 s of duration.

* **Ego**: the logged ego (``sdc``) where the log has one; otherwise (and for ``egos_per_log`` > 1) the vehicles
  observed without a gap over a whole window that move at least ``min_ego_travel_m``, longest first. Its rear axle
  is its box centre moved back by the ego vehicle's rear-axle offset; speeds, accelerations and headings are
  smoothed (Savitzky-Golay, 2.1 s, cubic): nuScenes' 2 Hz boxes resampled to 10 Hz move piecewise linearly.
* **Route**: the lanes the ego's logged path follows (:func:`~.lane_graph.match_lanes`, a Viterbi match over the
  lane graph: nearby centre lines with a matching heading, connected moves preferred), their roadblocks in order
  (a loop back into a roadblock already passed is cut), extended past the log's end along the best-aligned
  successors for ``route_extension_m``.
* **Reactive agents** (``closed_loop_reactive_agents``): vehicles observed at the window's start follow their logged
  path with the traffic model (IDM, red lights), their logged speed of each step as the IDM's desired speed (they
  drive as they did unless someone is in their way); everybody else (pedestrians, cyclists, static objects, vehicles
  that appear later) replays the log, as nuPlan's IDM agents do with their open-loop detection types.
* **Token**: ``<source>/<file stem>/<ego track>/<start step>``, stable across runs; ``scenario_type`` is the source.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from typing import List, Optional, Tuple

import numpy as np
import shapely
from scipy.signal import savgol_filter

from nuplan_te_planner.arrays import single_threaded_blas
from nuplan_te_planner.control import PACIFICA
from nuplan_te_planner.reallogs.lane_graph import match_lanes
from nuplan_te_planner.reallogs.log import DT_S, RecordedLog
from nuplan_te_planner.scenarios import geometry
from nuplan_te_planner.scenarios.scenario import EgoLog, Scenario
from nuplan_te_planner.scenarios.traffic import Actor, IDMParameters
from nuplan_te_planner.scene import AgentsHistory, AgentType

logger = logging.getLogger(__name__)

MAX_STEERING_RAD = np.pi / 3  # nuPlan's kinematic bicycle's steering bound
PATH_SMOOTHING_M = 8.0  # moving-average window of the reactive agents' logged paths [m]


@dataclass(frozen=True)
class WindowConfig:
    """How scenarios are cut from a log (steps of 0.1 s, metres)."""

    past_steps: int = 30
    min_past_steps: int = 22  # nuPlan's 2 s history buffer + 0.2 s
    min_duration_steps: int = 30
    preferred_duration_steps: int = 80
    max_duration_steps: int = 150
    future_steps: int = 80
    min_future_steps: int = 5  # nuPlan's log replay (16 poses over 8 s) reads 0.5 s after each iteration
    egos_per_log: int = 1
    min_ego_travel_m: float = 5.0
    route_extension_m: float = 150.0
    ego_lane_distance_m: float = 3.0
    route_pose_stride: int = 5  # every 0.5 s of the logged path is matched to the lanes
    smoothing_window_steps: int = 21
    # reactive agents' car following: recorded traffic keeps shorter gaps than Synth14's IDM defaults (1.2 s, 2 m)
    reactive_time_headway_s: float = 0.5
    reactive_min_gap_m: float = 1.0
    max_off_map_m: float = 0.3  # nuPlan's drivable-area tolerance


@dataclass(frozen=True)
class SkippedWindow:
    """A log (or ego) that gives no scenario, and why."""

    path: str
    reason: str


def file_stem(path: str) -> str:
    return os.path.splitext(os.path.basename(path))[0]


def longest_span(observed: np.ndarray) -> Tuple[int, int]:
    """The longest run of True in ``observed`` ``(T,)`` as (first, last) inclusive; (-1, -2) when none."""
    best, start, out = 0, None, (-1, -2)
    for k, v in enumerate(list(observed) + [False]):
        if v and start is None:
            start = k
        elif not v and start is not None:
            if k - start > best:
                best, out = k - start, (start, k - 1)
            start = None
    return out


def window_of(first: int, last: int, config: WindowConfig) -> Optional[Tuple[int, int, int]]:
    """(start step, duration, future) for an ego observed over ``first .. last``; None when too short."""
    available = last - first
    past = min(config.past_steps, available - config.min_duration_steps - config.min_future_steps)
    if past < config.min_past_steps:
        return None
    remaining = available - past
    duration = min(
        config.max_duration_steps,
        max(min(config.preferred_duration_steps, remaining - config.min_future_steps), remaining - config.future_steps),
    )
    future = min(config.future_steps, remaining - duration)
    return first + past, duration, future


def ego_candidates(log: RecordedLog, config: WindowConfig) -> List[Tuple[int, int, int]]:
    """``(track index, first, last)`` of every vehicle that can be the ego, best first (the logged ego always first;
    :func:`scenarios_of_log` takes the first ``egos_per_log`` that give a scenario)."""
    tracks = log.tracks
    out = []
    order = []
    for k in range(len(tracks)):
        if tracks.agent_type[k] != int(AgentType.VEHICLE):
            continue
        first, last = longest_span(tracks.observed[:, k])
        if window_of(first, last, config) is None:
            continue
        travel = float(np.linalg.norm(tracks.pose[last, k, :2] - tracks.pose[first, k, :2]))
        is_sdc = tracks.track_tokens[k] == log.sdc_track
        if not is_sdc and travel < config.min_ego_travel_m:
            continue
        order.append((not is_sdc, -(last - first), -travel, tracks.track_tokens[k], k, first, last))
    for entry in sorted(order):
        out.append((entry[4], entry[5], entry[6]))
    return out


def _smooth(values: np.ndarray, window: int, deriv: int = 0) -> np.ndarray:
    n = len(values)
    w = min(window, n if n % 2 else n - 1)
    if w < 5:
        return np.gradient(values, DT_S) if deriv else values.copy()
    with single_threaded_blas():  # the filter's least-squares fit: the same bits at any BLAS thread count
        return savgol_filter(values, w, 3, deriv=deriv, delta=DT_S, mode="interp")


def ego_log(center_pose: np.ndarray, window: int) -> EgoLog:
    """The expert's rear-axle log of a box-centre track ``(T, 3)``: smoothed positions and heading, body velocity
    and acceleration, steering from the yaw rate."""
    heading = _smooth(np.unwrap(center_pose[:, 2]), window)
    x = _smooth(center_pose[:, 0], window)
    y = _smooth(center_pose[:, 1], window)
    d = PACIFICA.rear_axle_to_center_m
    rear = np.stack([x - d * np.cos(heading), y - d * np.sin(heading)], 1)
    vx = _smooth(rear[:, 0], window, 1)
    vy = _smooth(rear[:, 1], window, 1)
    c, s = np.cos(heading), np.sin(heading)
    v_long = vx * c + vy * s
    v_lat = -vx * s + vy * c
    accel = _smooth(v_long, window, 1)
    yaw_rate = _smooth(heading, window, 1)
    speed = np.maximum(np.abs(v_long), 0.3)
    steering = np.where(np.abs(v_long) > 0.3, np.arctan(PACIFICA.wheel_base_m * yaw_rate / speed), 0.0)
    return EgoLog(
        pose=np.concatenate([rear, np.angle(np.exp(1j * heading))[:, None]], 1),
        velocity_body=np.stack([v_long, v_lat], 1),
        acceleration_body=np.stack([accel, np.zeros_like(accel)], 1),
        steering_angle=np.clip(steering, -MAX_STEERING_RAD, MAX_STEERING_RAD),
    )


def route_of(log: RecordedLog, pose: np.ndarray, config: WindowConfig) -> Tuple[str, ...]:
    """Roadblock ids of the lanes the rear-axle poses ``(T, 3)`` drive on, in order, extended along successors."""
    lanes = log.map.lanes
    sequence = match_lanes(log.map, pose[:: config.route_pose_stride], config.ego_lane_distance_m)
    if not sequence:
        return ()
    index = {lane_id: k for k, lane_id in enumerate(lanes.ids)}
    successors = lanes.successor_ids or tuple(() for _ in lanes.ids)
    lines = lanes.centerlines
    travelled, current, seen = 0.0, sequence[-1], set(sequence)
    while travelled < config.route_extension_m:
        nxt = [index[s] for s in successors[current] if s in index and index[s] not in seen]
        if not nxt:
            break
        end = lines.element(current)
        end_heading = geometry.headings(end)[-2] if len(end) > 1 else 0.0
        nxt.sort(key=lambda j: abs(np.angle(np.exp(1j * (geometry.headings(lines.element(j))[0] - end_heading)))))
        current = nxt[0]
        seen.add(current)
        sequence.append(current)
        travelled += float(geometry.arc_length(lines.element(current))[-1])
    route: List[str] = []
    for k in sequence:
        roadblock = lanes.roadblock_ids[k]
        if roadblock in route:  # back in a roadblock already passed (lanes overlapping at a merge): cut the loop
            del route[route.index(roadblock) + 1 :]
        else:
            route.append(roadblock)
    return tuple(route)


def _light_stops(path: np.ndarray, log: RecordedLog, tolerance_m: float = 1.5) -> List[Tuple[float, str]]:
    if len(path) < 2 or not log.lights:
        return []
    line = shapely.LineString(path)
    out = []
    for lane_id in log.lights:
        k = log.map.index_of(lane_id)
        entry = shapely.Point(log.map.lanes.centerlines.element(k)[0])
        if line.distance(entry) <= tolerance_m:
            out.append((float(line.project(entry)), lane_id))
    return out


def _actors(log: RecordedLog, agents: AgentsHistory, start: int) -> Tuple[Tuple[Actor, ...], Tuple[int, ...]]:
    """The traffic model's actors (one per agent, in order) and the agents that replay the log in reactive runs."""
    actors: List[Actor] = []
    replayed: List[int] = []
    speed = np.linalg.norm(agents.velocity, axis=-1)
    for k in range(len(agents)):
        kind = AgentType(int(agents.agent_type[k]))
        length, width = (float(v) for v in agents.size[start, k])
        seen = np.flatnonzero(agents.observed[start:, k]) + start
        if kind != AgentType.VEHICLE or not agents.observed[start, k] or len(seen) < 2:
            replayed.append(k)
            actors.append(Actor(kind, agents.pose[start, k, :2][None], length, width, static=True, reactive=False))
            continue
        points = agents.pose[seen, k, :2]
        keep = np.concatenate([[True], np.linalg.norm(np.diff(points, axis=0), axis=1) > 0.2])
        path = points[keep]
        if len(path) < 2 or geometry.arc_length(path)[-1] < 1.0:
            actors.append(Actor(kind, agents.pose[start, k, :2][None], length, width, static=True))
            continue
        # a tracked box jitters by decimetres: unsmoothed, its path's curvature would cap the traffic model's speed
        path = geometry.smooth(path, PATH_SMOOTHING_M)
        actors.append(
            Actor(
                kind,
                path,
                length,
                width,
                speed_mps=float(speed[start, k]),
                desired_speed_mps=float(max(np.max(speed[seen, k]), 1.0)),
                speed_profile_mps=speed[start:, k].copy(),
                light_stops=_light_stops(path, log),
            )
        )
    return tuple(actors), tuple(replayed)


def _box_corners(center_pose: np.ndarray) -> np.ndarray:
    """``(T, 4, 2)`` corners of the ego vehicle's box at box-centre poses ``(T, 3)``."""
    c, s = np.cos(center_pose[:, 2]), np.sin(center_pose[:, 2])
    half = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * [PACIFICA.length_m / 2, PACIFICA.width_m / 2]
    x = center_pose[:, None, 0] + half[None, :, 0] * c[:, None] - half[None, :, 1] * s[:, None]
    y = center_pose[:, None, 1] + half[None, :, 0] * s[:, None] + half[None, :, 1] * c[:, None]
    return np.stack([x, y], axis=-1)


def _lane_area(log: RecordedLog):
    """The union of the log's lane polygons (shapely), cached on the log."""
    cached = getattr(log, "_lane_area_cache", None)
    if cached is None:
        polygons = log.map.lanes.polygons
        rings = [polygons.element(k) for k in range(len(polygons))]
        cached = shapely.union_all(shapely.make_valid(np.array([shapely.Polygon(r) for r in rings], dtype=object)))
        object.__setattr__(log, "_lane_area_cache", cached)
    return cached


def cut_scenario(
    log: RecordedLog, ego_track: int, first: int, last: int, config: WindowConfig = WindowConfig()
) -> Scenario:
    """The scenario of ``log`` with track ``ego_track`` (observed over ``first .. last``) as the ego.

    :raises ValueError: the window is too short or the ego drives on no lane.
    """
    window = window_of(first, last, config)
    if window is None:
        raise ValueError(f"track {log.tracks.track_tokens[ego_track]} is observed {last - first + 1} steps: too short")
    start, duration, future = window
    lo = start - min(config.past_steps, start - first)
    hi = start + duration + future  # inclusive
    tracks = log.tracks
    ego = ego_log(tracks.pose[lo : hi + 1, ego_track], config.smoothing_window_steps)
    route = route_of(log, ego.pose, config)
    if not route:
        raise ValueError(f"the ego {tracks.track_tokens[ego_track]} drives on no lane of the map")
    corners = _box_corners(PACIFICA.center_pose(ego.pose[start - lo : start - lo + duration + 1]))  # (T, 4, 2)
    distance = shapely.distance(_lane_area(log), shapely.points(corners.reshape(-1, 2))).reshape(-1, 4)
    off_map = (distance > config.max_off_map_m).any(axis=1)
    if off_map.any():
        when = int(np.argmax(off_map)) * DT_S
        raise ValueError(
            f"the ego {tracks.track_tokens[ego_track]} leaves the map's lanes {when:.1f} s after the start "
            "(its box, as nuPlan's drivable-area metric sees it)"
        )
    others = np.array([k for k in range(len(tracks)) if k != ego_track], dtype=np.int64)
    seen = tracks.observed[lo : hi + 1][:, others].any(axis=0) if len(others) else np.zeros(0, bool)
    others = others[seen]
    steps = slice(lo, hi + 1)
    token = f"{log.source}/{file_stem(log.path)}"
    agents = AgentsHistory(
        tuple(f"{token}/{tracks.track_tokens[k]}" for k in others),
        tracks.agent_type[others],
        tracks.observed[steps][:, others],
        tracks.pose[steps][:, others],
        tracks.velocity[steps][:, others],
        tracks.size[steps][:, others],
    )
    start_in_window = start - lo
    actors, replayed = _actors(log, agents, start_in_window)
    ego_path = ego.pose[:, :2]
    keep = np.concatenate([[True], np.linalg.norm(np.diff(ego_path, axis=0), axis=1) > 0.05])
    ego_actor = Actor(
        AgentType.VEHICLE,
        ego_path[keep] if keep.sum() > 1 else ego_path[:1],
        PACIFICA.length_m,
        PACIFICA.width_m,
        center_offset_m=PACIFICA.rear_axle_to_center_m,
    )
    return Scenario(
        token=f"{token}/{tracks.track_tokens[ego_track]}/{start}",
        scenario_type=log.source,
        seed=0,
        map=log.map,
        route_roadblock_ids=route,
        time_s=np.arange(hi - lo + 1) * DT_S,
        ego=ego,
        agents=agents,
        lights={lane: states[steps].copy() for lane, states in log.lights.items()},
        agent_actors=actors,
        ego_actor=ego_actor,
        start_step=start_in_window,
        duration_steps=duration,
        traffic_start_step=start_in_window,
        replayed_agents=replayed,
        traffic_idm=IDMParameters(time_headway_s=config.reactive_time_headway_s, min_gap_m=config.reactive_min_gap_m),
    )


def scenarios_of_log(
    log: RecordedLog, config: WindowConfig = WindowConfig()
) -> Tuple[List[Scenario], List[SkippedWindow]]:
    """Every scenario of ``log`` (see :func:`ego_candidates`) and the reasons of the egos that gave none."""
    scenarios: List[Scenario] = []
    skipped: List[SkippedWindow] = []
    candidates = ego_candidates(log, config)
    if not candidates:
        longest = max(
            (longest_span(log.tracks.observed[:, k]) for k in range(len(log.tracks))), key=lambda s: s[1] - s[0]
        )
        needed = (config.min_past_steps + config.min_duration_steps + config.min_future_steps) * DT_S
        skipped.append(
            SkippedWindow(
                log.path,
                f"no vehicle observed long enough to be the ego (longest track "
                f"{(longest[1] - longest[0]) * DT_S:.1f} s, a window needs {needed:.1f} s)",
            )
        )
    errors: List[str] = []
    for k, first, last in candidates:
        if len(scenarios) >= max(config.egos_per_log, 1):
            break
        try:
            scenarios.append(cut_scenario(log, k, first, last, config))
        except ValueError as error:
            errors.append(str(error))
    for error in errors:
        logger.info("%s: %s", log.path, error)
    if candidates and not scenarios:
        skipped.append(
            SkippedWindow(log.path, f"none of {len(candidates)} possible egos gives a scenario (first: {errors[0]})")
        )
    return scenarios, skipped
