"""Write a Synth14 :class:`~nuplan_te_planner.scenarios.map.ScenarioMap` as a nuPlan map (GeoPackage + version json).

nuPlan's ``NuPlanMap`` (over ``GPKGMapsDB``) then serves it like a real city map: lanes, lane connectors, roadblocks,
roadblock connectors, baseline paths, boundaries, intersections, crosswalks, stop lines, car parks, road segments.
The layout follows ``shared/nuplan/DEVKIT.md`` and the devkit's readers (``nuplan/common/maps/nuplan_map``):

* one maps root for many maps, laid out as nuPlan's own: ``<root>/nuplan-maps-v1.0.json`` lists every map name and
  ``<root>/<map name>/<version>/map.gpkg`` holds each map. Every map has a name of its own (a Synth14 scenario's
  token, a recorded log's name), so that a process that is given only the map name finds the map as the simulation
  does: nuPlan's submission server (``run_submission_planner``) builds its map API from ``$NUPLAN_DATA_ROOT/maps``
  and the name that ``RemotePlanner`` sends. ``GPKGMapsDB`` also opens its four hard-coded locations
  (:data:`MAP_LOCATIONS`) when it starts: the first map written to a root is linked there as well;
* integer fids, unique across layers (lanes and connectors ``1..E``, then one offset per layer), numeric id columns;
* every layer in the projected CRS :data:`CRS` (coordinates are written as they are: local metres), the ``meta``
  table names it; a layer the map lacks holds one dummy polygon far away, so that every layer exists.

The string ids of the Synth14 map become integer fids; :class:`MapExport` keeps both directions.

nuPlan links lanes only through lane connectors (a lane's outgoing edges are the connectors that leave it) and
roadblocks only through roadblock connectors. Where Synth14 links two lanes directly (consecutive pieces of a road),
:func:`with_lane_connectors` first carves a short connector out of the joint: the last point (1 m) of the first lane
and the first point of the second become a 3-point connector, inside a new roadblock connector between the two
roadblocks; :meth:`MapExport.route` inserts those into a route. Drivable area, kerbs and lane geometry are otherwise
unchanged.
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil
from dataclasses import dataclass, replace
from typing import Dict, List, Sequence, Tuple

import numpy as np

from nuplan_te_planner.devkit import require_devkit

require_devkit()

import geopandas as gpd  # noqa: E402
import pandas as pd  # noqa: E402
import pyogrio  # noqa: E402
import shapely  # noqa: E402

from nuplan_te_planner.scenarios import geometry  # noqa: E402
from nuplan_te_planner.scenarios.map import ScenarioMap  # noqa: E402
from nuplan_te_planner.scene import LaneSet, PolylineSet, TrafficLightStatus  # noqa: E402

#: ``GPKGMapsDB`` opens all four of these.
MAP_LOCATIONS = ("sg-one-north", "us-ma-boston", "us-nv-las-vegas-strip", "us-pa-pittsburgh-hazelwood")
#: The name of a map written without one (the four locations above are nuPlan's and are not served as maps).
LOCATION = "us-nv-las-vegas-strip"
#: Characters a map name may hold (it is a folder name and a key of the version json).
_MAP_NAME_CHARACTERS = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_-.")
MAP_VERSION = "nuplan-maps-v1.0"
#: Per-location map version (a folder name).
LOCATION_VERSION = "synth14"
#: A projected CRS (UTM zone 11N, Las Vegas); coordinates are not transformed.
CRS = "EPSG:32611"
#: nuPlan's ``StopLineType.TRAFFIC_LIGHT``.
STOP_LINE_TRAFFIC_LIGHT = 2
_FID_OFFSET = {
    "roadblock": 100_000,
    "boundary": 200_000,
    "baseline": 300_000,
    "stop_line": 400_000,
    "crosswalk": 500_000,
    "intersection": 600_000,
    "carpark": 700_000,
    "road_segment": 800_000,
    "dummy": 900_000,
}
_FAR_AWAY = shapely.box(1.0e5, 1.0e5, 1.0e5 + 1.0, 1.0e5 + 1.0)


@dataclass(frozen=True)
class MapExport:
    """Where a map was written and how its ids map to nuPlan fids.

    :param maps_root: folder holding ``nuplan-maps-v1.0.json``. :param map_version: ``GPKGMapsDB``'s version name.
    :param location: the map name to ask the maps DB for (``map_api.map_name``).
    :param lane_fid: Synth14 lane / connector id -> fid. :param roadblock_fid: roadblock (connector) id -> fid.
    :param joint_blocks: ``(roadblock, next roadblock)`` -> the roadblock connector carved between them.
    """

    maps_root: str
    map_version: str
    location: str
    lane_fid: Dict[str, int]
    roadblock_fid: Dict[str, int]
    joint_blocks: Dict[Tuple[str, str], str]

    def route(self, route_roadblock_ids: Sequence[str]) -> List[str]:
        """A Synth14 route as nuPlan roadblock (connector) fids, with the carved joint connectors inserted."""
        out: List[str] = []
        for k, block in enumerate(route_roadblock_ids):
            if k and (route_roadblock_ids[k - 1], block) in self.joint_blocks:
                out.append(str(self.roadblock_fid[self.joint_blocks[(route_roadblock_ids[k - 1], block)]]))
            out.append(str(self.roadblock_fid[block]))
        return out

    @property
    def lane_id_of(self) -> Dict[str, str]:
        """nuPlan lane / connector id (string of the fid) -> Synth14 id."""
        return {str(fid): lane for lane, fid in self.lane_fid.items()}


def _polygon(ring: np.ndarray) -> shapely.Polygon:
    polygon = shapely.Polygon(ring)
    return polygon if polygon.is_valid else shapely.make_valid(polygon).buffer(0)


def _frame(rows: Dict[str, Sequence[object]], geometry: Sequence[object]) -> gpd.GeoDataFrame:
    if len(geometry) == 0:
        rows = {k: [0] for k in rows}
        rows["fid"] = [_FID_OFFSET["dummy"]]
        geometry = [_FAR_AWAY]
    return gpd.GeoDataFrame(pd.DataFrame(rows), geometry=list(geometry), crs=CRS)


def _lane_index(scenario_map: ScenarioMap, members: List[int]) -> Dict[int, int]:
    """0 = leftmost lane of a roadblock, by the lateral offset of the lanes' midpoints from the first lane."""
    lines = scenario_map.lanes.centerlines
    first = lines.element(members[0])
    mid = first[len(first) // 2]
    step = first[min(len(first) // 2 + 1, len(first) - 1)] - first[max(len(first) // 2 - 1, 0)]
    left = np.array([-step[1], step[0]]) / max(np.linalg.norm(step), 1e-9)
    offsets = [float(np.dot(lines.element(i)[len(lines.element(i)) // 2] - mid, left)) for i in members]
    order = np.argsort(-np.asarray(offsets), kind="stable")
    return {members[k]: rank for rank, k in enumerate(order)}


def with_lane_connectors(
    scenario_map: ScenarioMap, keep_lane_polygons: bool = False
) -> Tuple[ScenarioMap, Dict[Tuple[str, str], str]]:
    """The map with a connector carved out of every direct lane -> lane link (see the module docstring).

    ``keep_lane_polygons``: the existing elements keep their polygons (recorded maps, whose lane polygons were made
    disjoint and must stay so for nuPlan's metrics); otherwise every polygon is rebuilt from the trimmed centre line
    and the width, as Synth14's maps are written.

    :return: the new map and ``(roadblock, next roadblock) -> new roadblock connector id``.
    """
    lanes = scenario_map.lanes
    if lanes.successor_ids is None:
        raise ValueError("a map to export needs successor ids (MapBuilder provides them)")
    is_connector = dict(zip(lanes.ids, lanes.is_connector))
    links = [
        (a, b)
        for a, successors in zip(lanes.ids, lanes.successor_ids)
        for b in successors
        if not is_connector[a] and not is_connector[b]
    ]
    if not links:
        return scenario_map, {}
    index = {lane: i for i, lane in enumerate(lanes.ids)}
    lines = {lane: lanes.centerlines.element(i) for i, lane in enumerate(lanes.ids)}
    trim_end = {a for a, _ in links if len(lines[a]) >= 4}
    trim_start = {b for _, b in links if len(lines[b]) >= 4}
    joints: Dict[Tuple[str, str], str] = {}
    rows = []  # (id, line, roadblock, width, speed, connector, successors)
    for i, lane in enumerate(lanes.ids):
        line = lines[lane]
        line = line[1:] if lane in trim_start else line
        line = line[:-1] if lane in trim_end else line
        successors = [f"{lane}__{b}" if (lane, b) in links else b for b in lanes.successor_ids[i]]
        rows.append(
            [
                lane,
                line,
                lanes.roadblock_ids[i],
                scenario_map.widths_m[i],
                lanes.speed_limit_mps[i],
                bool(lanes.is_connector[i]),
                successors,
            ]
        )
    for a, b in links:
        block_pair = (lanes.roadblock_ids[index[a]], lanes.roadblock_ids[index[b]])
        block = joints.setdefault(block_pair, f"{block_pair[0]}__{block_pair[1]}")
        start = lines[a][-2] if a in trim_end else lines[a][-1]
        end = lines[b][1] if b in trim_start else lines[b][0]
        line = np.stack([start, 0.5 * (lines[a][-1] + lines[b][0]), end])
        rows.append(
            [f"{a}__{b}", line, block, scenario_map.widths_m[index[a]], lanes.speed_limit_mps[index[a]], True, [b]]
        )
    lefts, rights, rings = (list(x) for x in zip(*(geometry.lane_polygon(row[1], row[3]) for row in rows)))
    if keep_lane_polygons and lanes.polygons is not None:
        for i in range(len(lanes.ids)):  # rows start with the existing elements, in order
            rings[i] = lanes.polygons.element(i)
    new_lanes = LaneSet(
        ids=tuple(row[0] for row in rows),
        centerlines=PolylineSet.from_arrays([row[1] for row in rows]),
        traffic_light=np.full(len(rows), int(TrafficLightStatus.UNKNOWN)),
        on_route=np.zeros(len(rows), dtype=bool),
        is_connector=np.array([row[5] for row in rows], dtype=bool),
        speed_limit_mps=np.array([row[4] for row in rows], dtype=np.float64),
        roadblock_ids=tuple(row[2] for row in rows),
        polygons=PolylineSet.from_arrays(rings),
        successor_ids=tuple(tuple(row[6]) for row in rows),
    )
    new_map = replace(
        scenario_map,
        lanes=new_lanes,
        left_boundaries=PolylineSet.from_arrays(lefts),
        right_boundaries=PolylineSet.from_arrays(rights),
        widths_m=np.array([row[3] for row in rows], dtype=np.float64),
    )
    return new_map, joints


def write_map(
    scenario_map: ScenarioMap, maps_root: str, map_name: str = LOCATION, keep_lane_polygons: bool = False
) -> MapExport:
    """Write ``scenario_map`` as map ``map_name`` under ``maps_root`` (created; other maps there stay) and return
    the fid tables.

    Direct lane -> lane links are first replaced by carved connectors (:func:`with_lane_connectors`, which also takes
    ``keep_lane_polygons``). The GeoPackage is written to a temporary file and moved into place, and the version
    json is updated under a file lock, so that processes writing maps to one root at the same time do not clash.

    :raises ValueError: ``map_name`` is empty, holds characters other than letters, digits, ``_``, ``-`` and ``.``,
        or names one of nuPlan's locations other than :data:`LOCATION`.
    """
    if not map_name or not set(map_name) <= _MAP_NAME_CHARACTERS or map_name.startswith("."):
        raise ValueError(f"map name {map_name!r}: use letters, digits, '_', '-' and '.' (it becomes a folder name)")
    if map_name in MAP_LOCATIONS and map_name != LOCATION:
        raise ValueError(f"map name {map_name!r} is one of nuPlan's locations: choose another")
    scenario_map, joints = with_lane_connectors(scenario_map, keep_lane_polygons)
    lanes = scenario_map.lanes
    e = len(lanes)
    if lanes.polygons is None or lanes.successor_ids is None:
        raise ValueError("a map to export needs lane polygons and successor ids (MapBuilder provides both)")
    lane_fid = {lane: k + 1 for k, lane in enumerate(lanes.ids)}
    roadblocks = list(dict.fromkeys(lanes.roadblock_ids))
    roadblock_fid = {rb: _FID_OFFSET["roadblock"] + k for k, rb in enumerate(roadblocks)}
    polygons = [_polygon(lanes.polygons.element(i)) for i in range(e)]
    predecessors: Dict[str, List[str]] = {lane: [] for lane in lanes.ids}
    for lane, successors in zip(lanes.ids, lanes.successor_ids):
        for successor in successors:
            predecessors[successor].append(lane)
    index_of = {lane: i for i, lane in enumerate(lanes.ids)}

    # boundaries: left then right of each element
    left_fid = [_FID_OFFSET["boundary"] + 2 * i for i in range(e)]
    right_fid = [_FID_OFFSET["boundary"] + 2 * i + 1 for i in range(e)]
    boundaries = _frame(
        {"fid": left_fid + right_fid, "boundary_type_fid": [0] * (2 * e)},
        [shapely.LineString(scenario_map.left_boundaries.element(i)) for i in range(e)]
        + [shapely.LineString(scenario_map.right_boundaries.element(i)) for i in range(e)],
    )
    baseline = _frame(
        {
            "fid": [_FID_OFFSET["baseline"] + i for i in range(e)],
            "lane_fid": [float(lane_fid[lanes.ids[i]]) if not lanes.is_connector[i] else np.nan for i in range(e)],
            "lane_connector_fid": [
                float(lane_fid[lanes.ids[i]]) if lanes.is_connector[i] else np.nan for i in range(e)
            ],
        },
        [shapely.LineString(lanes.centerlines.element(i)) for i in range(e)],
    )

    intersections = [_polygon(r) for r in _rings(scenario_map.intersections)]
    intersection_fid = [_FID_OFFSET["intersection"] + k for k in range(len(intersections))]

    def intersection_of(geometry: object) -> int:
        for fid, polygon in zip(intersection_fid, intersections):
            if polygon.intersects(shapely.centroid(geometry)):
                return fid
        return 0

    stop_fids: Dict[str, List[int]] = {}
    stop_geoms = [_polygon(r) for r in _rings(scenario_map.stop_lines)]
    for k, lane in enumerate(scenario_map.stop_line_lanes):
        stop_fids.setdefault(lane, []).append(_FID_OFFSET["stop_line"] + k)
    lights = set(scenario_map.light_lanes)

    lane_rows = [i for i in range(e) if not lanes.is_connector[i]]
    connector_rows = [i for i in range(e) if lanes.is_connector[i]]
    lane_index: Dict[int, int] = {}
    for rb in roadblocks:
        members = [i for i in lane_rows if lanes.roadblock_ids[i] == rb]
        if members:
            lane_index.update(_lane_index(scenario_map, members))

    lanes_polygons = _frame(
        {
            "fid": [lane_fid[lanes.ids[i]] for i in lane_rows],
            "lane_fid": [lane_fid[lanes.ids[i]] for i in lane_rows],
            "lane_group_fid": [roadblock_fid[lanes.roadblock_ids[i]] for i in lane_rows],
            "lane_index": [lane_index[i] for i in lane_rows],
            "speed_limit_mps": [float(lanes.speed_limit_mps[i]) for i in lane_rows],
            "left_boundary_fid": [left_fid[i] for i in lane_rows],
            "right_boundary_fid": [right_fid[i] for i in lane_rows],
        },
        [polygons[i] for i in lane_rows],
    )

    def lane_group_of(lane_ids: Sequence[str]) -> int:
        groups = [
            roadblock_fid[lanes.roadblock_ids[index_of[x]]] for x in lane_ids if not lanes.is_connector[index_of[x]]
        ]
        return groups[0] if groups else 0

    connector_geoms = [polygons[i] for i in connector_rows]
    lane_connectors = _frame(
        {
            "fid": [lane_fid[lanes.ids[i]] for i in connector_rows],
            "exit_lane_fid": [
                lane_fid[predecessors[lanes.ids[i]][0]] if predecessors[lanes.ids[i]] else 0 for i in connector_rows
            ],
            "entry_lane_fid": [
                lane_fid[lanes.successor_ids[i][0]] if lanes.successor_ids[i] else 0 for i in connector_rows
            ],
            "lane_group_connector_fid": [roadblock_fid[lanes.roadblock_ids[i]] for i in connector_rows],
            "speed_limit_mps": [float(lanes.speed_limit_mps[i]) for i in connector_rows],
            "traffic_light_stop_line_fids": [
                ",".join(str(f) for f in stop_fids.get(lanes.ids[i], [])) if lanes.ids[i] in lights else ""
                for i in connector_rows
            ],
            "intersection_fid": [intersection_of(polygons[i]) for i in connector_rows],
        },
        connector_geoms,
    )
    connector_polygons = _frame(
        {
            "fid": [_FID_OFFSET["dummy"] + 1 + k for k in range(len(connector_rows))],
            "lane_connector_fid": [lane_fid[lanes.ids[i]] for i in connector_rows],
            "left_boundary_fid": [left_fid[i] for i in connector_rows],
            "right_boundary_fid": [right_fid[i] for i in connector_rows],
        },
        connector_geoms,
    )

    block_rows: Dict[str, List[int]] = {}
    for i in range(e):
        block_rows.setdefault(lanes.roadblock_ids[i], []).append(i)
    plain_blocks = [rb for rb in roadblocks if not lanes.is_connector[block_rows[rb][0]]]
    connector_blocks = [rb for rb in roadblocks if lanes.is_connector[block_rows[rb][0]]]

    def block_polygon(rb: str) -> object:
        return shapely.union_all([polygons[i] for i in block_rows[rb]]).buffer(0)

    lane_groups = _frame(
        {"fid": [roadblock_fid[rb] for rb in plain_blocks]}, [block_polygon(rb) for rb in plain_blocks]
    )
    group_connectors = _frame(
        {
            "fid": [roadblock_fid[rb] for rb in connector_blocks],
            "from_lane_group_fid": [
                lane_group_of([p for i in block_rows[rb] for p in predecessors[lanes.ids[i]]])
                for rb in connector_blocks
            ],
            "to_lane_group_fid": [
                lane_group_of([s for i in block_rows[rb] for s in lanes.successor_ids[i]]) for rb in connector_blocks
            ],
            "intersection_fid": [intersection_of(block_polygon(rb)) for rb in connector_blocks],
        },
        [block_polygon(rb) for rb in connector_blocks],
    )

    def area_layer(kind: str, rings: List[np.ndarray]) -> gpd.GeoDataFrame:
        return _frame({"fid": [_FID_OFFSET[kind] + k for k in range(len(rings))]}, [_polygon(r) for r in rings])

    layers = {
        "lanes_polygons": lanes_polygons,
        "lane_groups_polygons": lane_groups,
        "lane_group_connectors": group_connectors,
        "lane_connectors": lane_connectors,
        "gen_lane_connectors_scaled_width_polygons": connector_polygons,
        "baseline_paths": baseline,
        "boundaries": boundaries,
        "intersections": _frame({"fid": intersection_fid}, intersections),
        "crosswalks": area_layer("crosswalk", _rings(scenario_map.crosswalks)),
        "walkways": _frame({"fid": []}, []),
        "carpark_areas": area_layer("carpark", _rings(scenario_map.carparks)),
        "road_segments": area_layer("road_segment", _rings(scenario_map.road_segments)),
        "generic_drivable_areas": _frame({"fid": []}, []),
        "stop_polygons": _frame(
            {
                "fid": [_FID_OFFSET["stop_line"] + k for k in range(len(stop_geoms))],
                "stop_polygon_type_fid": [STOP_LINE_TRAFFIC_LIGHT] * len(stop_geoms),
            },
            stop_geoms,
        ),
    }
    os.makedirs(maps_root, exist_ok=True)
    folder = os.path.join(maps_root, map_name, LOCATION_VERSION)
    os.makedirs(folder, exist_ok=True)
    path = os.path.join(folder, "map.gpkg")
    partial = os.path.join(folder, f".map.{os.getpid()}.partial.gpkg")  # GDAL wants the .gpkg ending
    if os.path.exists(partial):
        os.remove(partial)
    for name, frame in layers.items():
        frame.to_file(partial, layer=name, driver="GPKG", engine="pyogrio")
    meta = pd.DataFrame({"key": ["projectedCoordSystem"], "value": [CRS]})
    pyogrio.write_dataframe(meta, partial, layer="meta", driver="GPKG")
    os.replace(partial, path)
    _register_map(maps_root, map_name, path)
    return MapExport(maps_root, MAP_VERSION, map_name, lane_fid, roadblock_fid, joints)


def _rings(polylines: object) -> List[np.ndarray]:
    return [polylines.element(i) for i in range(len(polylines))]


def _register_map(maps_root: str, map_name: str, path: str) -> None:
    """Add ``map_name`` to the root's version json (and link ``path`` to nuPlan's four locations that have no map
    yet), under an exclusive lock of ``<root>/.maps.lock``."""
    with open(os.path.join(maps_root, ".maps.lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            for location in MAP_LOCATIONS:
                target = os.path.join(maps_root, location, LOCATION_VERSION, "map.gpkg")
                if location != map_name and not os.path.exists(target):
                    os.makedirs(os.path.dirname(target), exist_ok=True)
                    _link_or_copy(path, target)
            version_file = os.path.join(maps_root, f"{MAP_VERSION}.json")
            listed: Dict[str, object] = {}
            if os.path.exists(version_file):
                with open(version_file) as handle:
                    listed = json.load(handle)
            for name in (*MAP_LOCATIONS, map_name):
                listed[name] = {"version": LOCATION_VERSION, "layers": {}}
            partial = f"{version_file}.{os.getpid()}.partial"
            with open(partial, "w") as handle:
                json.dump(listed, handle, indent=1, sort_keys=True)
            os.replace(partial, version_file)
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def _link_or_copy(source: str, target: str) -> None:
    try:
        os.link(source, target)
    except OSError:
        shutil.copyfile(source, target)
