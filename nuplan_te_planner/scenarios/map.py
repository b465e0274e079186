"""A whole synthetic map in nuPlan's terms (lanes, lane connectors, roadblocks, intersections, crosswalks, stop lines,
car parks, traffic lights) and the per-step :class:`~nuplan_te_planner.scene.MapContext` cut from it.

Units: metres, metres per second, global frame. Lanes and lane connectors are both elements of one
:class:`~nuplan_te_planner.scene.LaneSet` (``is_connector`` tells them apart); a lane belongs to a roadblock (nuPlan's
lane group), a connector to a roadblock connector. The layout was chosen so that a later exporter can write nuPlan's
GeoPackage layers one to one (``lanes_polygons``, ``lane_connectors``, ``baseline_paths``, ``boundaries``, ...).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from nuplan_te_planner.scenarios import geometry
from nuplan_te_planner.scene import LaneSet, MapContext, PolylineSet, TrafficLightStatus


def lane_subset(lanes: LaneSet, indices: np.ndarray, on_route: np.ndarray, lights: np.ndarray) -> LaneSet:
    """The elements at ``indices`` with the given route flags and light states; successors outside are dropped."""
    keep = set(lanes.ids[i] for i in indices)
    successors = None
    if lanes.successor_ids is not None:
        successors = tuple(tuple(s for s in lanes.successor_ids[i] if s in keep) for i in indices)
    return LaneSet(
        ids=tuple(lanes.ids[i] for i in indices),
        centerlines=lanes.centerlines.subset(indices),
        traffic_light=lights,
        on_route=on_route,
        is_connector=lanes.is_connector[indices],
        speed_limit_mps=lanes.speed_limit_mps[indices],
        roadblock_ids=tuple(lanes.roadblock_ids[i] for i in indices),
        polygons=lanes.polygons.subset(indices) if lanes.polygons is not None else None,
        successor_ids=successors,
    )


@dataclass(frozen=True)
class ScenarioMap:
    """Every map element of a scenario.

    :param lanes: all lanes and connectors (``traffic_light`` all UNKNOWN, ``on_route`` all False: both are per step).
    :param left_boundaries: / :param right_boundaries: per element, its boundary polylines.
    :param widths_m: ``(E,)`` lane widths.
    :param light_lanes: ids of the connectors that carry a traffic light.
    :param intersections: / :param crosswalks: / :param carparks: polygon rings.
    :param road_segments: kerb-to-kerb rings of the roadblocks (nuPlan's ``road_segments``, part of the drivable area).
    :param stop_lines: stop-line rings; ``stop_line_lanes`` the connector each belongs to.
    """

    lanes: LaneSet
    left_boundaries: PolylineSet
    right_boundaries: PolylineSet
    widths_m: np.ndarray
    light_lanes: Tuple[str, ...] = ()
    intersections: PolylineSet = field(default_factory=PolylineSet.empty)
    crosswalks: PolylineSet = field(default_factory=PolylineSet.empty)
    carparks: PolylineSet = field(default_factory=PolylineSet.empty)
    road_segments: PolylineSet = field(default_factory=PolylineSet.empty)
    stop_lines: PolylineSet = field(default_factory=PolylineSet.empty)
    stop_line_lanes: Tuple[str, ...] = ()

    @cached_property
    def _roadblocks(self) -> np.ndarray:
        return np.array(self.lanes.roadblock_ids, dtype=object)

    def index_of(self, lane_id: str) -> int:
        return self.lanes.ids.index(lane_id)

    def centerline(self, lane_id: str) -> np.ndarray:
        return self.lanes.centerlines.element(self.index_of(lane_id))

    def path(self, lane_ids: Sequence[str]) -> np.ndarray:
        """The joined centre lines of consecutive elements."""
        return geometry.join(*[self.centerline(i) for i in lane_ids])

    @cached_property
    def drivable_area(self) -> PolylineSet:
        """Drivable-area rings: road segments, every lane and connector polygon, intersections and car parks."""
        rings = [self.road_segments.element(i) for i in range(len(self.road_segments))]
        rings += [self.lanes.polygons.element(i) for i in range(len(self.lanes))] if self.lanes.polygons else []
        rings += [self.intersections.element(i) for i in range(len(self.intersections))]
        rings += [self.carparks.element(i) for i in range(len(self.carparks))]
        return PolylineSet.from_arrays(rings)

    def context(
        self,
        center_xy: np.ndarray,
        radius_m: float,
        route_roadblock_ids: Sequence[str],
        light_states: Mapping[str, int],
    ) -> MapContext:
        """The elements within ``radius_m`` of ``center_xy`` (nearest point), with route flags and light states."""
        center = np.asarray(center_xy, dtype=np.float64)[:2]
        near = np.flatnonzero(self.lanes.centerlines.min_distance_to(center) <= radius_m)
        on_route = np.isin(self._roadblocks[near], np.asarray(list(route_roadblock_ids), dtype=object))
        lights = np.full(len(near), int(TrafficLightStatus.UNKNOWN), dtype=np.int64)
        if light_states:
            position = {lane_id: k for k, lane_id in enumerate(self.lanes.ids[i] for i in near)}
            for lane_id, state in light_states.items():
                if lane_id in position:
                    lights[position[lane_id]] = int(state)
        lanes = lane_subset(self.lanes, near, on_route, lights)
        crosswalks = self.crosswalks
        if len(crosswalks):
            crosswalks = crosswalks.subset(np.flatnonzero(crosswalks.min_distance_to(center) <= radius_m))
        stop_lines = self.stop_lines
        if len(stop_lines):
            stop_lines = stop_lines.subset(np.flatnonzero(stop_lines.min_distance_to(center) <= radius_m))
        drivable = self.drivable_area
        drivable = drivable.subset(np.flatnonzero(drivable.min_distance_to(center) <= radius_m + 50.0))
        return MapContext(lanes=lanes, crosswalks=crosswalks, drivable_area=drivable, stop_lines=stop_lines)


class MapBuilder:
    """Collects elements and builds a :class:`ScenarioMap`. Ids are strings; polygons come from the centre lines."""

    def __init__(self, lane_width_m: float = 3.5, speed_limit_mps: float = 13.4, spacing_m: float = 1.0) -> None:
        self.lane_width_m = lane_width_m
        self.speed_limit_mps = speed_limit_mps
        self.spacing_m = spacing_m
        self._lanes: List[Dict[str, object]] = []
        self._successors: Dict[str, List[str]] = {}
        self._lights: List[str] = []
        self._rings: Dict[str, List[np.ndarray]] = {
            "intersections": [],
            "crosswalks": [],
            "carparks": [],
            "road_segments": [],
            "stop_lines": [],
        }
        self._stop_line_lanes: List[str] = []

    def lane(
        self,
        lane_id: str,
        centerline: np.ndarray,
        roadblock: str,
        *,
        width_m: Optional[float] = None,
        speed_limit_mps: Optional[float] = None,
        connector: bool = False,
    ) -> str:
        if lane_id in self._successors:
            raise ValueError(f"lane id {lane_id!r} is used twice")
        line = geometry.resample(np.asarray(centerline, dtype=np.float64), self.spacing_m)
        width = self.lane_width_m if width_m is None else width_m
        left, right, ring = geometry.lane_polygon(line, width)
        self._lanes.append(
            dict(
                id=lane_id,
                line=line,
                left=left,
                right=right,
                ring=ring,
                roadblock=roadblock,
                width=width,
                speed=self.speed_limit_mps if speed_limit_mps is None else speed_limit_mps,
                connector=connector,
            )
        )
        self._successors[lane_id] = []
        return lane_id

    def centerline(self, lane_id: str) -> np.ndarray:
        """The (resampled) centre line of an element added so far."""
        for entry in self._lanes:
            if entry["id"] == lane_id:
                return entry["line"]
        raise KeyError(f"unknown lane {lane_id!r}")

    def connect(self, from_id: str, to_id: str) -> None:
        for lane_id in (from_id, to_id):
            if lane_id not in self._successors:
                raise KeyError(f"unknown lane {lane_id!r}")
        self._successors[from_id].append(to_id)

    def traffic_light(self, connector_id: str) -> None:
        self._lights.append(connector_id)

    def intersection(self, ring: np.ndarray) -> None:
        self._rings["intersections"].append(np.asarray(ring, dtype=np.float64))

    def crosswalk(self, ring: np.ndarray) -> None:
        self._rings["crosswalks"].append(np.asarray(ring, dtype=np.float64))

    def road_segment(self, ring: np.ndarray) -> None:
        self._rings["road_segments"].append(np.asarray(ring, dtype=np.float64))

    def carpark(self, ring: np.ndarray) -> None:
        self._rings["carparks"].append(np.asarray(ring, dtype=np.float64))

    def stop_line(self, connector_id: str, depth_m: float = 0.5) -> None:
        """A stop line across the entry of ``connector_id``."""
        lane = next(entry for entry in self._lanes if entry["id"] == connector_id)
        line = lane["line"]
        h = geometry.headings(line)[0]
        back = line[0] - depth_m * np.array([np.cos(h), np.sin(h)])
        normal = np.array([-np.sin(h), np.cos(h)]) * lane["width"] / 2.0
        self._rings["stop_lines"].append(np.array([back + normal, line[0] + normal, line[0] - normal, back - normal]))
        self._stop_line_lanes.append(connector_id)

    def build(self) -> ScenarioMap:
        if not self._lanes:
            raise ValueError("a map needs at least one lane")
        lanes = LaneSet(
            ids=tuple(entry["id"] for entry in self._lanes),
            centerlines=PolylineSet.from_arrays([entry["line"] for entry in self._lanes]),
            traffic_light=np.full(len(self._lanes), int(TrafficLightStatus.UNKNOWN)),
            on_route=np.zeros(len(self._lanes), dtype=bool),
            is_connector=np.array([entry["connector"] for entry in self._lanes], dtype=bool),
            speed_limit_mps=np.array([entry["speed"] for entry in self._lanes], dtype=np.float64),
            roadblock_ids=tuple(entry["roadblock"] for entry in self._lanes),
            polygons=PolylineSet.from_arrays([entry["ring"] for entry in self._lanes]),
            successor_ids=tuple(tuple(self._successors[entry["id"]]) for entry in self._lanes),
        )
        rings = {k: PolylineSet.from_arrays(v) for k, v in self._rings.items()}
        return ScenarioMap(
            lanes=lanes,
            left_boundaries=PolylineSet.from_arrays([entry["left"] for entry in self._lanes]),
            right_boundaries=PolylineSet.from_arrays([entry["right"] for entry in self._lanes]),
            widths_m=np.array([entry["width"] for entry in self._lanes], dtype=np.float64),
            light_lanes=tuple(self._lights),
            intersections=rings["intersections"],
            crosswalks=rings["crosswalks"],
            carparks=rings["carparks"],
            road_segments=rings["road_segments"],
            stop_lines=rings["stop_lines"],
            stop_line_lanes=tuple(self._stop_line_lanes),
        )
