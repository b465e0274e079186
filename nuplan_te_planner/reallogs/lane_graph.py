"""Lane records of a recorded log -> a :class:`~nuplan_te_planner.scenarios.map.ScenarioMap` in nuPlan's terms.

Recorded maps give less than nuPlan's: some give lane polygons, some per-point widths, some neither; some give
connectivity, some not; none gives nuPlan's roadblocks (lane groups). What is missing is rebuilt from the geometry:

* **Polygons**: given rings are kept; otherwise the centre line offset by half the given widths (per point, left and
  right), otherwise by half of :attr:`LaneGraphConfig.default_width_m`.
* **Successors**: given ones are kept; a lane without any (the source wrote none) gets as successors the lanes whose
  first centre-line point lies within ``join_distance_m`` of its last point with a heading within
  ``join_heading_rad``.
* **Roadblocks** (nuPlan's lane groups): lanes side by side in the same direction, linked by the source's
  same-direction neighbours or, where it gives none, by their polygons touching along ``min_shared_length_m`` with
  parallel headings, form one roadblock (connected components). A connector's roadblock connector is the pair of
  roadblocks it joins (``<from>-><to>``), as nuPlan groups lane connectors.
* **Connectors** (lanes inside intersections): the source's flag where it has one; otherwise a lane is a connector
  when it leaves a fork (its predecessor has several successors) or ends a merge (it has several predecessors) and
  is short (at most ``max_connector_length_m``). As in nuPlan, a connector leaves a lane and enters a lane: one that
  starts or ends nowhere (the map's border) or at another connector is kept as a lane. The connectors' areas are
  the map's intersections (nuPlan's metrics and IDM agents ask whether a point is in one).

Everything here is in the log's global frame, metres, radians.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import shapely

from nuplan_te_planner.scenarios import geometry
from nuplan_te_planner.scenarios.map import ScenarioMap
from nuplan_te_planner.scene import LaneSet, PolylineSet, TrafficLightStatus


@dataclass(frozen=True)
class LaneRecord:
    """One lane as a source gives it.

    :param lane_id: the source's id (unique in the log).
    :param centerline: ``(P, 2)`` centre line in driving direction [m].
    :param polygon: optional ``(Q, 2)`` ring of the lane's area.
    :param half_widths_m: optional ``(P, 2)`` left and right distance from the centre line to the edges, per point.
    :param successors: / :param predecessors: ids of the lanes it leads into / comes from; None: not given.
    :param neighbors: ids of the lanes beside it in the same direction (None: not given).
    :param speed_limit_mps: NaN where unknown.
    :param is_connector: the source's "inside an intersection" flag; None: not given.
    """

    lane_id: str
    centerline: np.ndarray
    polygon: Optional[np.ndarray] = None
    half_widths_m: Optional[np.ndarray] = None
    successors: Optional[Tuple[str, ...]] = None
    predecessors: Optional[Tuple[str, ...]] = None
    neighbors: Optional[Tuple[str, ...]] = None
    speed_limit_mps: float = float("nan")
    is_connector: Optional[bool] = None


@dataclass(frozen=True)
class LaneGraphConfig:
    """How missing map parts are rebuilt (metres, radians)."""

    default_width_m: float = 3.5
    join_distance_m: float = 1.0
    join_heading_rad: float = np.pi / 4
    neighbor_gap_m: float = 0.5
    neighbor_heading_rad: float = np.pi / 9
    min_shared_length_m: float = 3.0
    max_connector_length_m: float = 60.0
    resample_spacing_m: float = 1.0


@dataclass
class MapExtras:
    """What a source gives besides lanes: crosswalk / stop-line / drivable rings and the lanes that carry lights."""

    crosswalks: List[np.ndarray] = field(default_factory=list)
    stop_lines: List[np.ndarray] = field(default_factory=list)
    stop_line_lanes: List[str] = field(default_factory=list)
    carparks: List[np.ndarray] = field(default_factory=list)
    light_lanes: List[str] = field(default_factory=list)


def clean_polyline(points: np.ndarray, min_step_m: float = 1e-3) -> np.ndarray:
    """``(P, 2)`` finite points with repeated ones removed (a polyline with fewer than 2 left is returned as is)."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, np.asarray(points).shape[-1])[:, :2]
    points = points[np.isfinite(points).all(axis=1)]
    if len(points) < 2:
        return points
    keep = np.concatenate([[True], np.linalg.norm(np.diff(points, axis=0), axis=1) > min_step_m])
    return points[keep]


def _boundaries(record: LaneRecord, line: np.ndarray, width_m: float) -> Tuple[np.ndarray, np.ndarray]:
    if record.half_widths_m is not None and len(record.half_widths_m) == len(record.centerline):
        raw = clean_polyline(record.centerline)
        hw = np.asarray(record.half_widths_m, dtype=np.float64)
        if len(raw) == len(hw) and np.isfinite(hw).all() and (hw > 0.2).all():
            s_raw = geometry.arc_length(raw)
            s = geometry.arc_length(line) * (s_raw[-1] / max(geometry.arc_length(line)[-1], 1e-9))
            left_w = np.interp(s, s_raw, hw[:, 0])
            right_w = np.interp(s, s_raw, hw[:, 1])
            normal_left = geometry.offset(line, 1.0) - line
            return line + normal_left * left_w[:, None], line - normal_left * right_w[:, None]
    return geometry.offset(line, width_m / 2.0), geometry.offset(line, -width_m / 2.0)


def _valid_ring(ring: Optional[np.ndarray]) -> Optional[np.ndarray]:
    if ring is None:
        return None
    ring = clean_polyline(ring)
    if len(ring) < 3:
        return None
    polygon = shapely.make_valid(shapely.Polygon(ring))
    if polygon.is_empty or polygon.area < 0.5:
        return None
    if polygon.geom_type != "Polygon":  # a self-touching ring: keep its largest part
        parts = [g for g in getattr(polygon, "geoms", []) if g.geom_type == "Polygon"]
        if not parts:
            return None
        polygon = max(parts, key=lambda g: g.area)
    return np.asarray(polygon.exterior.coords)[:-1, :2]


def build_map(
    records: Sequence[LaneRecord], extras: Optional[MapExtras] = None, config: LaneGraphConfig = LaneGraphConfig()
) -> Tuple[ScenarioMap, List[str]]:
    """The map of ``records`` (lanes with fewer than 2 distinct points are dropped) and notes on what was rebuilt.

    :raises ValueError: no usable lane.
    """
    extras = extras or MapExtras()
    notes: List[str] = []
    lanes: List[LaneRecord] = []
    lines: List[np.ndarray] = []
    dropped = 0
    for record in records:
        line = clean_polyline(record.centerline)
        if len(line) < 2 or geometry.arc_length(line)[-1] < 0.5:
            dropped += 1
            continue
        lanes.append(record)
        lines.append(geometry.resample(line, config.resample_spacing_m))
    if dropped:
        notes.append(f"{dropped} lanes without a usable centre line dropped")
    if not lanes:
        raise ValueError("the log has no lane with a usable centre line")
    ids = [r.lane_id for r in lanes]
    if len(set(ids)) != len(ids):
        raise ValueError("lane ids must be unique")
    known = set(ids)
    n = len(lanes)

    # polygons and boundaries
    rings, lefts, rights, widths = [], [], [], []
    rebuilt_polygons = 0
    for record, line in zip(lanes, lines):
        ring = _valid_ring(record.polygon)
        given_width = None
        if ring is not None:
            given_width = float(np.clip(shapely.Polygon(ring).area / max(geometry.arc_length(line)[-1], 1.0), 2.0, 6.0))
        width = given_width or config.default_width_m
        if record.half_widths_m is not None:
            hw = np.asarray(record.half_widths_m, dtype=np.float64)
            if hw.size and np.isfinite(hw).all():
                width = float(np.clip(np.median(hw.sum(axis=1)), 2.0, 8.0))
        left, right = _boundaries(record, line, width)
        if ring is None:
            rebuilt_polygons += 1
            ring = np.concatenate([left, right[::-1]], axis=0)
        rings.append(ring)
        lefts.append(left)
        rights.append(right)
        widths.append(width)
    if rebuilt_polygons:
        notes.append(f"{rebuilt_polygons} lane polygons built from centre lines and widths")

    # successors
    starts = np.array([line[0] for line in lines])
    ends = np.array([line[-1] for line in lines])
    start_heading = np.array([geometry.headings(line)[0] for line in lines])
    end_heading = np.array([geometry.headings(line)[-2] for line in lines])
    successors: List[List[str]] = []
    rebuilt = 0
    for k, record in enumerate(lanes):
        if record.successors is not None and (record.successors or record.predecessors is not None):
            successors.append([s for s in record.successors if s in known])
            continue
        close = np.linalg.norm(starts - ends[k], axis=1) <= config.join_distance_m
        aligned = np.abs(np.angle(np.exp(1j * (start_heading - end_heading[k])))) <= config.join_heading_rad
        found = np.flatnonzero(close & aligned)
        successors.append([ids[j] for j in found if j != k])
        rebuilt += 1
    for k, record in enumerate(lanes):  # predecessors a source gives but successors it does not
        for p in record.predecessors or ():
            if p in known:
                j = ids.index(p)
                if ids[k] not in successors[j]:
                    successors[j].append(ids[k])
    if rebuilt:
        notes.append(f"connectivity rebuilt from geometry for {rebuilt} lanes")
    index = {lane_id: k for k, lane_id in enumerate(ids)}
    predecessors: List[List[int]] = [[] for _ in range(n)]
    for k, succ in enumerate(successors):
        for s in succ:
            predecessors[index[s]].append(k)

    # connectors
    lengths = np.array([geometry.arc_length(line)[-1] for line in lines])
    is_connector = np.zeros(n, dtype=bool)
    for k, record in enumerate(lanes):
        if record.is_connector is not None:
            is_connector[k] = record.is_connector
            continue
        fork = any(len(successors[p]) > 1 for p in predecessors[k])
        merge = len(predecessors[k]) > 1
        is_connector[k] = (fork or merge) and lengths[k] <= config.max_connector_length_m
    for lane_id in extras.light_lanes:
        if lane_id in index:
            is_connector[index[lane_id]] = True
    # nuPlan's topology: a connector joins lanes (it leaves one and enters one); one that starts or ends nowhere, or
    # at another connector, is a lane (repeated until none changes: a demoted connector can make its neighbour valid)
    demoted = 0
    for _ in range(n):
        invalid = [
            k
            for k in np.flatnonzero(is_connector)
            if not predecessors[k]
            or not successors[k]
            or any(is_connector[p] for p in predecessors[k])
            or any(is_connector[index[x]] for x in successors[k])
        ]
        if not invalid:
            break
        # demote the ones at the chain ends first (no predecessor or no successor), else all
        ends = [k for k in invalid if not predecessors[k] or not successors[k]]
        for k in ends or invalid:
            is_connector[k] = False
            demoted += 1
    if demoted:
        notes.append(f"{demoted} connectors that do not join two lanes kept as lanes")

    overlaps = _make_lanes_disjoint(rings, is_connector)
    if overlaps:
        notes.append(
            f"{overlaps} lane polygons cut where they overlapped an earlier lane (nuPlan's lanes are disjoint)"
        )

    # roadblocks: same-direction side-by-side lanes (not connectors)
    parent = list(range(n))

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    def union(a: int, b: int) -> None:
        ra, rb = find(a), find(b)
        if ra != rb:
            parent[max(ra, rb)] = min(ra, rb)

    given_neighbors = any(r.neighbors is not None for r in lanes)
    if given_neighbors:
        for k, record in enumerate(lanes):
            for other in record.neighbors or ():
                if other in index and is_connector[k] == is_connector[index[other]]:
                    union(k, index[other])
    else:
        polygons = shapely.polygons([shapely.linearrings(r) for r in rings])
        tree = shapely.STRtree(polygons)
        pairs = tree.query(polygons, predicate="dwithin", distance=config.neighbor_gap_m)
        mid_heading = np.array([geometry.headings(line)[len(line) // 2] for line in lines])
        boundaries = shapely.boundary(polygons)
        for a, b in pairs.T:
            if a >= b or is_connector[a] != is_connector[b] or is_connector[a]:
                continue
            if abs(np.angle(np.exp(1j * (mid_heading[a] - mid_heading[b])))) > config.neighbor_heading_rad:
                continue
            if ids[b] in successors[a] or ids[a] in successors[b]:
                continue
            shared = shapely.intersection(shapely.buffer(boundaries[a], config.neighbor_gap_m), boundaries[b]).length
            if shared >= config.min_shared_length_m:
                union(int(a), int(b))
        notes.append("roadblocks grouped from lane geometry (the source gives no neighbours)")
    group = [find(k) for k in range(n)]
    lane_roadblock = {k: f"rb_{ids[group[k]]}" for k in range(n) if not is_connector[k]}
    roadblock_ids: List[str] = []
    for k in range(n):
        if not is_connector[k]:
            roadblock_ids.append(lane_roadblock[k])
            continue
        before = sorted({lane_roadblock.get(p, f"c_{ids[p]}") for p in predecessors[k]})
        after = sorted({lane_roadblock.get(index[s], f"c_{s}") for s in successors[k]})
        roadblock_ids.append(f"{'+'.join(before) or 'start'}->{'+'.join(after) or 'end'}")

    lane_set = LaneSet(
        ids=tuple(ids),
        centerlines=PolylineSet.from_arrays(lines),
        traffic_light=np.full(n, int(TrafficLightStatus.UNKNOWN)),
        on_route=np.zeros(n, dtype=bool),
        is_connector=is_connector,
        speed_limit_mps=np.array([r.speed_limit_mps for r in lanes], dtype=np.float64),
        roadblock_ids=tuple(roadblock_ids),
        polygons=PolylineSet.from_arrays(rings),
        successor_ids=tuple(tuple(s) for s in successors),
    )
    stop_pairs = [(ring, lane) for ring, lane in zip(extras.stop_lines, extras.stop_line_lanes) if lane in index]
    road_segments = _roadblock_areas(rings, roadblock_ids)
    scenario_map = ScenarioMap(
        lanes=lane_set,
        left_boundaries=PolylineSet.from_arrays(lefts),
        right_boundaries=PolylineSet.from_arrays(rights),
        widths_m=np.array(widths, dtype=np.float64),
        light_lanes=tuple(lane for lane in dict.fromkeys(extras.light_lanes) if lane in index),
        crosswalks=PolylineSet.from_arrays([r for r in (_valid_ring(c) for c in extras.crosswalks) if r is not None]),
        carparks=PolylineSet.from_arrays([r for r in (_valid_ring(c) for c in extras.carparks) if r is not None]),
        road_segments=PolylineSet.from_arrays(road_segments),
        # nuPlan's intersections hold its lane connectors, and its metrics (time to collision, the route of the
        # progress metrics) and IDM agents ask whether a point is in one: a recorded map's are its connectors' areas,
        # so that nuPlan's test and the devkit-free metrics' (the centre on a connector) agree
        intersections=PolylineSet.from_arrays([rings[k] for k in np.flatnonzero(is_connector)]),
        stop_lines=PolylineSet.from_arrays([ring for ring, _ in stop_pairs]),
        stop_line_lanes=tuple(lane for _, lane in stop_pairs),
    )
    return scenario_map, notes


def _roadblock_areas(rings: List[np.ndarray], roadblock_ids: Sequence[str]) -> List[np.ndarray]:
    """The exterior rings of each roadblock's lane polygons' union: the road segments (and junction areas) that
    nuPlan's drivable area is made of. Recorded maps know no kerb beyond the lanes, so the drivable area is the
    lanes' area, as the devkit-free scorer sees it (per roadblock, so that a median between two roads stays out)."""
    members: Dict[str, List[int]] = {}
    for k, roadblock in enumerate(roadblock_ids):
        members.setdefault(roadblock, []).append(k)
    out: List[np.ndarray] = []
    for roadblock in sorted(members):
        union = shapely.union_all([shapely.make_valid(shapely.Polygon(rings[k])) for k in members[roadblock]])
        for part in getattr(union, "geoms", [union]):
            if part.geom_type == "Polygon" and part.area > 0.5:
                out.append(np.asarray(part.exterior.coords)[:-1, :2])
    return out


def _make_lanes_disjoint(rings: List[np.ndarray], is_connector: np.ndarray, min_overlap_m2: float = 1e-6) -> int:
    """Cut every lane's polygon (not a connector's) where it overlaps an earlier lane's, in place; returns how many
    were cut. nuPlan's lanes never overlap (its metrics look up *the* lane under a point), recorded maps' lanes do
    at merges and where polygons were rebuilt from widths; the union of the lanes, the drivable area, is unchanged.
    A cut that leaves several parts keeps the largest; a lane that another covers whole keeps its polygon."""
    lanes = np.flatnonzero(~is_connector)
    if len(lanes) < 2:
        return 0
    polygons = [shapely.make_valid(shapely.Polygon(rings[k])) for k in lanes]
    tree = shapely.STRtree(polygons)
    pairs = tree.query(polygons, predicate="intersects")
    earlier: Dict[int, List[int]] = {}
    for a, b in pairs.T:
        if b < a:
            earlier.setdefault(int(a), []).append(int(b))
    cut = 0
    for a in sorted(earlier):
        others = shapely.union_all([polygons[b] for b in earlier[a]])
        overlap = shapely.intersection(polygons[a], others).area
        if overlap < min_overlap_m2:
            continue
        rest = shapely.make_valid(shapely.difference(polygons[a], others))
        parts = [g for g in getattr(rest, "geoms", [rest]) if g.geom_type == "Polygon" and not g.is_empty]
        if not parts or max(g.area for g in parts) < min_overlap_m2:
            continue
        polygons[a] = max(parts, key=lambda g: g.area)
        rings[lanes[a]] = np.asarray(polygons[a].exterior.coords)[:-1, :2]
        cut += 1
    return cut


def lane_candidates_of_poses(
    scenario_map: ScenarioMap, pose: np.ndarray, max_distance_m: float = 3.0, max_heading_rad: float = np.pi / 3
) -> List[Dict[int, float]]:
    """Per pose ``(T, 3)``: lane element -> distance [m] of its nearest centre-line point, for the elements within
    ``max_distance_m`` whose local heading is within ``max_heading_rad`` of the pose's."""
    lanes = scenario_map.lanes
    points = lanes.centerlines.points_xy
    element = lanes.centerlines.element_index
    heading = _point_headings(lanes.centerlines)
    out: List[Dict[int, float]] = [{} for _ in range(len(pose))]
    pairs = shapely.STRtree(shapely.points(points)).query(
        shapely.points(pose[:, :2]), predicate="dwithin", distance=max_distance_m
    )
    if pairs.size == 0:
        return out
    t, p = pairs
    d = np.linalg.norm(points[p] - pose[t, :2], axis=1)
    ok = np.abs(np.angle(np.exp(1j * (heading[p] - pose[t, 2])))) <= max_heading_rad
    for ti, e, di in zip(t[ok], element[p[ok]], d[ok]):
        if di < out[ti].get(int(e), np.inf):
            out[ti][int(e)] = float(di)
    return out


def match_lanes(
    scenario_map: ScenarioMap,
    pose: np.ndarray,
    max_distance_m: float = 3.0,
    switch_cost_m: float = 0.5,
    jump_cost_m: float = 50.0,
) -> List[int]:
    """The lane elements a driven path ``(T, 3)`` follows, in order: a Viterbi match over the lane graph.

    Each pose may sit on any nearby lane (cost: its distance to the centre line); from one pose to the next the path
    stays on its lane, moves to a successor (or a successor's successor: short connectors), or changes to a lane of
    the same roadblock (each costs ``switch_cost_m``); anything else is a jump (``jump_cost_m``), taken only where the
    map leaves no connected way. Where lanes overlap (merges, junctions) this keeps the route on one connected path
    instead of flickering between them. Poses with no lane near are left out."""
    lanes = scenario_map.lanes
    candidates = [c for c in lane_candidates_of_poses(scenario_map, pose, max_distance_m) if c]
    if not candidates:
        return []
    index = {lane_id: k for k, lane_id in enumerate(lanes.ids)}
    successors = [[index[x] for x in succ if x in index] for succ in (lanes.successor_ids or [()] * len(lanes))]
    reach = [set(s) | {y for x in s for y in successors[x]} for s in successors]
    roadblock = lanes.roadblock_ids

    def step_cost(a: int, b: int) -> float:
        if a == b:
            return 0.0
        if b in reach[a] or roadblock[a] == roadblock[b]:
            return switch_cost_m
        return jump_cost_m

    cost = dict(candidates[0])
    back: List[Dict[int, int]] = []
    for current in candidates[1:]:
        new_cost, pointer = {}, {}
        for b, distance in current.items():
            a_best = min(cost, key=lambda a: cost[a] + step_cost(a, b))
            new_cost[b] = cost[a_best] + step_cost(a_best, b) + distance
            pointer[b] = a_best
        cost = new_cost
        back.append(pointer)
    last = min(cost, key=cost.get)
    path = [last]
    for pointer in reversed(back):
        path.append(pointer[path[-1]])
    path.reverse()
    sequence: List[int] = []
    for k in path:
        if not sequence or sequence[-1] != k:
            sequence.append(k)
    return sequence


def _point_headings(lines: PolylineSet) -> np.ndarray:
    out = np.zeros(len(lines.points_xy))
    for k in range(len(lines)):
        a, b = lines.starts[k], lines.starts[k + 1]
        out[a:b] = geometry.headings(lines.points_xy[a:b]) if b - a >= 2 else 0.0
    return out
