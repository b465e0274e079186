"""Input hygiene before a planning step: what a simulation may hand over that the planner must survive.

:func:`sanitize_scene` returns a scene the rest of the step can trust, and a message for every repair (the planner
puts them in ``report.reasons`` and the log):

* **ego**: a non-finite current pose or velocity is the caller's mistake (``ValueError``); a non-finite current
  acceleration becomes 0, a non-finite steering angle is dropped (the controller estimates it from the yaw rate), a
  non-finite past sample takes the next finite one's values;
* **agents**: duplicate track tokens keep their first agent; an agent whose current state is not finite is dropped;
  a non-finite past sample becomes unobserved; a negative box length or width is taken as its magnitude (the same
  box); a zero one stays (a point or a line still collides);
* **map**, per element (the others stay): lane centre lines, lane polygons, crosswalks, drivable-area rings and stop
  lines with a non-finite or absurd coordinate (beyond 1e8 m), or too few distinct points once repeated points are
  removed (2 for a line, 3 for a ring), are dropped, a lane with its centre line and polygon together.
"""

from __future__ import annotations

import dataclasses
from typing import List, Optional, Tuple

import numpy as np

from nuplan_te_planner.scene import AgentsHistory, EgoHistory, LaneSet, MapContext, PolylineSet, Scene

#: Coordinates beyond this magnitude [m] are no place on Earth in any projected frame (UTM: < 1e7).
MAX_COORDINATE_M = 1e8


def clean_polylines(polylines: PolylineSet, min_points: int) -> Tuple[PolylineSet, np.ndarray]:
    """Drop repeated consecutive points; flag elements with a non-finite or absurd point or fewer than
    ``min_points`` distinct points.

    :return: the cleaned set (every element, flagged ones included, so that indices stay) and ``(E,)`` bool, True
        for the usable elements.
    """
    e = len(polylines)
    if e == 0:
        return polylines, np.zeros(0, dtype=bool)
    points = polylines.points_xy
    index = polylines.element_index
    sane = np.isfinite(points).all(-1) & (np.abs(points) <= MAX_COORDINATE_M).all(-1)
    usable = np.bincount(index, weights=~sane, minlength=e) == 0
    first = np.zeros(len(points), dtype=bool)
    first[polylines.starts[:-1]] = True
    repeat = np.zeros(len(points), dtype=bool)
    repeat[1:] = (points[1:] == points[:-1]).all(-1) & ~first[1:]
    distinct = np.bincount(index, weights=~repeat, minlength=e)
    usable &= distinct >= min_points
    if not repeat.any():
        return polylines, usable
    keep = ~repeat
    starts = np.concatenate([[0], np.cumsum(np.bincount(index[keep], minlength=e))])
    return PolylineSet(points[keep], starts), usable


def _subset_lanes(lanes: LaneSet, keep: np.ndarray, centerlines: PolylineSet, polygons: Optional[PolylineSet]):
    kept = np.flatnonzero(keep)
    return LaneSet(
        tuple(lanes.ids[i] for i in kept),
        centerlines.subset(kept),
        lanes.traffic_light[kept],
        lanes.on_route[kept],
        lanes.is_connector[kept],
        lanes.speed_limit_mps[kept],
        tuple(lanes.roadblock_ids[i] for i in kept),
        None if polygons is None else polygons.subset(kept),
        None if lanes.successor_ids is None else tuple(lanes.successor_ids[i] for i in kept),
    )


def sanitize_map(map_context: MapContext) -> Tuple[MapContext, List[str]]:
    """The map with unusable elements dropped (see the module docstring), and what was dropped."""
    messages: List[str] = []
    lanes = map_context.lanes
    centerlines, keep = clean_polylines(lanes.centerlines, 2)
    polygons = lanes.polygons
    if polygons is not None:
        polygons, rings_ok = clean_polylines(polygons, 3)
        keep &= rings_ok
    if not keep.all():
        dropped = [lanes.ids[i] for i in np.flatnonzero(~keep)]
        messages.append(f"dropped {len(dropped)} lanes with non-finite or degenerate geometry: {dropped}")
    if not keep.all() or centerlines is not lanes.centerlines or polygons is not lanes.polygons:
        lanes = _subset_lanes(lanes, keep, centerlines, polygons)
    layers = {}
    for name in ("crosswalks", "drivable_area", "stop_lines"):
        original = getattr(map_context, name)
        cleaned, usable = clean_polylines(original, 3)
        if not usable.all():
            messages.append(
                f"dropped {int((~usable).sum())} of {len(usable)} {name} rings with non-finite or degenerate geometry"
            )
            cleaned = cleaned.subset(np.flatnonzero(usable))
        layers[name] = cleaned
    if lanes is map_context.lanes and all(layers[n] is getattr(map_context, n) for n in layers):
        return map_context, messages
    return MapContext(lanes, **layers), messages


def _sanitize_ego(ego: EgoHistory) -> Tuple[EgoHistory, List[str]]:
    if not (np.isfinite(ego.current_pose).all() and np.isfinite(ego.velocity_body[-1]).all()):
        raise ValueError("the ego's current pose or velocity is not finite; the planner cannot start from it")
    messages: List[str] = []
    pose, velocity, acceleration = ego.pose.copy(), ego.velocity_body.copy(), ego.acceleration_body.copy()
    steering = ego.steering_angle
    if not np.isfinite(acceleration[-1]).all():
        acceleration[-1] = np.where(np.isfinite(acceleration[-1]), acceleration[-1], 0.0)
        messages.append("the ego's current acceleration is not finite: taken as 0")
    if steering is not None and not np.isfinite(steering).all():
        steering = None
        messages.append("the ego's steering angle is not finite: estimated from the yaw rate instead")
    broken = ~(np.isfinite(pose).all(-1) & np.isfinite(velocity).all(-1) & np.isfinite(acceleration).all(-1))
    if broken.any():  # each broken sample takes the values of the next sound one (the current one is sound)
        steps = np.arange(len(broken))
        source = np.minimum.accumulate(np.where(broken, len(broken), steps)[::-1])[::-1]
        pose, velocity, acceleration = pose[source], velocity[source], acceleration[source]
        messages.append(f"{int(broken.sum())} past ego samples were not finite: each takes the next sample's values")
    if not messages:
        return ego, messages
    return EgoHistory(ego.time_s, pose, velocity, acceleration, steering), messages


def _sanitize_agents(agents: AgentsHistory) -> Tuple[AgentsHistory, List[str]]:
    messages: List[str] = []
    if len(agents) == 0:
        return agents, messages
    tokens = agents.track_tokens
    unique = np.zeros(len(tokens), dtype=bool)
    unique[np.unique(np.array(tokens), return_index=True)[1]] = True  # the first agent of each token
    if not unique.all():
        duplicated = sorted(set(np.array(tokens)[~unique].tolist()))
        messages.append(f"duplicate track tokens: kept the first agent of each of {duplicated}")
    sample_ok = (
        np.isfinite(agents.pose).all(-1) & np.isfinite(agents.velocity).all(-1) & np.isfinite(agents.size).all(-1)
    )
    observed = agents.observed & sample_ok
    keep = unique & (observed[-1] | ~agents.observed[-1])  # drop only agents present now with a broken state
    present_broken = unique & ~keep
    if present_broken.any():
        dropped = [tokens[i] for i in np.flatnonzero(present_broken)]
        messages.append(f"dropped agents with a non-finite current state: {dropped}")
    past_broken = (agents.observed & ~sample_ok)[:-1][:, keep]
    if past_broken.any():
        messages.append(f"{int(past_broken.sum())} non-finite past agent samples marked unobserved")
    negative = (observed[..., None] & (agents.size < 0)).any(axis=(0, 2)) & keep
    if negative.any():
        flipped = [tokens[i] for i in np.flatnonzero(negative)]
        messages.append(f"negative box sizes taken as their magnitude: {flipped}")
    if keep.all() and (observed == agents.observed).all() and not negative.any():
        return agents, messages
    clean = AgentsHistory(
        tuple(tokens[i] for i in np.flatnonzero(keep)),
        agents.agent_type[keep],
        observed[:, keep],
        np.where(observed[..., None], agents.pose, 0.0)[:, keep],
        np.where(observed[..., None], agents.velocity, 0.0)[:, keep],
        np.where(observed[..., None], np.abs(agents.size), 0.0)[:, keep],
    )
    return clean, messages


def sanitize_scene(scene: Scene) -> Tuple[Scene, List[str]]:
    """A scene the planning step can trust, and a message for every repair (see the module docstring).

    :raises ValueError: if the ego's current pose or velocity is not finite (a caller's mistake).
    """
    ego, ego_messages = _sanitize_ego(scene.ego)
    agents, agent_messages = _sanitize_agents(scene.agents)
    map_context, map_messages = sanitize_map(scene.map)
    messages = ego_messages + agent_messages + map_messages
    if ego is scene.ego and agents is scene.agents and map_context is scene.map:
        return scene, messages
    return dataclasses.replace(scene, ego=ego, agents=agents, map=map_context), messages
