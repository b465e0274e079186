"""Helpers shared by the scenario families: actors on lane paths, light stops, seeded randomness."""

from __future__ import annotations

import zlib
from typing import List, Sequence, Tuple

import numpy as np

from nuplan_te_planner.control import PACIFICA
from nuplan_te_planner.scenarios import geometry
from nuplan_te_planner.scenarios.map import ScenarioMap
from nuplan_te_planner.scenarios.traffic import Actor
from nuplan_te_planner.scene import AgentType

EGO_LENGTH_M = PACIFICA.length_m
EGO_WIDTH_M = PACIFICA.width_m


def rng_for(scenario_type: str, seed: int) -> np.random.Generator:
    """The same (type, seed) always gives the same stream; different types differ."""
    return np.random.default_rng([zlib.crc32(scenario_type.encode()), int(seed)])


def light_stops(scenario_map: ScenarioMap, lane_ids: Sequence[str], path_xy: np.ndarray) -> List[Tuple[float, str]]:
    """Arc lengths along ``path_xy`` where it enters the light-controlled connectors among ``lane_ids``."""
    out = []
    s_path = geometry.arc_length(path_xy)
    for lane_id in lane_ids:
        if lane_id in scenario_map.light_lanes:
            entry = scenario_map.centerline(lane_id)[0]
            k = int(np.argmin(np.linalg.norm(path_xy - entry, axis=1)))
            out.append((float(s_path[k]), lane_id))
    return out


def ego(
    scenario_map: ScenarioMap,
    lane_ids: Sequence[str],
    s0_m: float,
    speed_mps: float,
    desired_mps: float,
    path_xy: np.ndarray = None,
    **kwargs,
) -> Actor:
    path = geometry.smooth(scenario_map.path(lane_ids) if path_xy is None else path_xy)
    return Actor(
        AgentType.VEHICLE,
        path,
        EGO_LENGTH_M,
        EGO_WIDTH_M,
        s0_m,
        speed_mps,
        desired_mps,
        light_stops=light_stops(scenario_map, lane_ids, path),
        center_offset_m=PACIFICA.rear_axle_to_center_m,
        **kwargs,
    )


def vehicle(
    scenario_map: ScenarioMap,
    lane_ids: Sequence[str],
    s0_m: float,
    speed_mps: float,
    desired_mps: float,
    length_m: float = 4.6,
    width_m: float = 1.9,
    path_xy: np.ndarray = None,
    **kwargs,
) -> Actor:
    path = scenario_map.path(lane_ids) if path_xy is None else path_xy
    return Actor(
        AgentType.VEHICLE,
        path,
        length_m,
        width_m,
        s0_m,
        speed_mps,
        desired_mps,
        light_stops=light_stops(scenario_map, lane_ids, path),
        **kwargs,
    )


def pedestrian(start_xy, end_xy, speed_mps: float, start_time_s: float) -> Actor:
    line = np.array([start_xy, end_xy], dtype=np.float64)
    return Actor(
        AgentType.PEDESTRIAN,
        line,
        0.6,
        0.6,
        0.0,
        0.0,
        speed_mps,
        priority=100,
        start_time_s=start_time_s,
        reactive=False,
    )


def static_object(
    xy,
    heading_rad: float = 0.0,
    length_m: float = 0.5,
    width_m: float = 0.5,
    agent_type: AgentType = AgentType.STATIC_OBJECT,
) -> Actor:
    point = np.asarray(xy, dtype=np.float64)
    direction = np.array([np.cos(heading_rad), np.sin(heading_rad)]) * 1e-3
    return Actor(agent_type, np.array([point, point + direction]), length_m, width_m, 0.0, 0.0, 0.0, static=True)


def spaced_positions(
    rng: np.random.Generator, count: int, low: float, high: float, min_gap: float, avoid: Sequence[float] = ()
) -> List[float]:
    """Up to ``count`` arc lengths in [low, high] at least ``min_gap`` apart (and from ``avoid``)."""
    chosen: List[float] = []
    for _ in range(count * 20):
        if len(chosen) == count:
            break
        s = float(rng.uniform(low, high))
        if all(abs(s - c) >= min_gap for c in list(chosen) + list(avoid)):
            chosen.append(s)
    return sorted(chosen)
