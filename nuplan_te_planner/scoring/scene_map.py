"""The map queries the scorer and the centre-line proposals need, built once per planning step from a Scene.

Everything is in the global frame [m]. Lane polygons come from ``LaneSet.polygons``; a scene without them gets
centre lines buffered by ``lane_half_width_m`` (logged). The drivable area is ``MapContext.drivable_area``, or the lane
polygons where the scene has none. Connectivity is ``LaneSet.successor_ids`` or, where absent, inferred from the
geometry.
"""

from __future__ import annotations

import hashlib
import logging
from collections import OrderedDict
from dataclasses import dataclass
from functools import cached_property
from typing import Dict, List, Optional, Tuple

import numpy as np
import shapely

from nuplan_te_planner.angles import principal_value, wrap_angle
from nuplan_te_planner.arrays import clamp
from nuplan_te_planner.scene import MapContext, PolylineSet, Scene, TrafficLightStatus
from nuplan_te_planner.scoring.geometry import PolylineLocator, box_corners

logger = logging.getLogger(__name__)

#: Spacing [m] of the points on a reference path that :meth:`ReferencePath.may_be_within` looks up.
NEAR_PATH_SPACING_M = 1.0


@dataclass(frozen=True)
class MapConfig:
    """Map-side settings of the scorer.

    :param lane_half_width_m: half width of the lanes buffered from centre lines when a scene has no lane polygons.
    :param successor_gap_m: inferred connectivity: largest gap from one element's end to the next one's start.
    :param successor_heading_rad: inferred connectivity: largest heading change across the junction.
    :param start_lane_heading_rad: the route path starts in a lane whose direction is within this of the ego's.
    :param start_lane_search_m: how far from the ego's rear axle a start lane's centre line may be when the lane does
        not contain it.
    :param path_length_m: length of the route path ahead of the ego.
    :param red_light_box_length_m: red lights on the route become a box this long at the connector's entry.
    """

    lane_half_width_m: float = 1.75
    successor_gap_m: float = 0.5
    successor_heading_rad: float = np.deg2rad(45.0)
    start_lane_heading_rad: float = np.deg2rad(60.0)
    start_lane_search_m: float = 5.0
    path_length_m: float = 200.0
    red_light_box_length_m: float = 1.0


#: A polygon of less area [m^2] (a ring folded onto a line, a few centimetres across) holds nothing.
MIN_POLYGON_AREA_M2 = 1e-3


def _rings_to_polygons(rings: PolylineSet) -> np.ndarray:
    """Exterior rings -> valid shapely polygons (vectorised; rings with fewer than 3 points become empty)."""
    if len(rings) == 0:
        return np.zeros(0, dtype=object)
    usable = rings.lengths >= 3
    polygons = np.array([shapely.Polygon()] * len(rings), dtype=object)
    if usable.any():
        subset = rings if usable.all() else rings.subset(np.flatnonzero(usable))
        ring_geoms = shapely.linearrings(subset.points_xy, indices=subset.element_index)
        polygons[usable] = shapely.make_valid(shapely.polygons(ring_geoms))
    return polygons


@dataclass(frozen=True)
class ReferencePath:
    """A polyline along the route from the ego's lane on (global frame).

    :param xy: ``(P, 2)`` points [m]. :param arc_m: ``(P,)`` arc length [m].
    :param heading: ``(P,)`` the path's direction at each point [rad], unwrapped (no jumps of 2 pi): the bisector of
        the two segments that meet there (the segment's own at the ends); :meth:`sample` interpolates it along the
        arc, so that a path offset sideways along the normal is continuous at the vertices of a curve.
    :param lane_index: ``(P,)`` the LaneSet element each point comes from.
    :param speed_limit_mps: ``(P,)`` speed limit there (NaN where unknown).
    :param red_light_stops_m: arc lengths where the path enters a lane connector whose light is red.
    """

    xy: np.ndarray
    arc_m: np.ndarray
    heading: np.ndarray
    lane_index: np.ndarray
    speed_limit_mps: np.ndarray
    red_light_stops_m: np.ndarray

    @property
    def length_m(self) -> float:
        return float(self.arc_m[-1])

    @cached_property
    def locator(self) -> PolylineLocator:
        """The path's :class:`~nuplan_te_planner.scoring.geometry.PolylineLocator` (samples
        :data:`NEAR_PATH_SPACING_M` apart)."""
        return PolylineLocator(self.xy, NEAR_PATH_SPACING_M)

    @property
    def line(self) -> shapely.LineString:
        return self.locator.line

    def project(self, points_xy: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """Arc length and signed lateral offset (left positive) [m] of each point ``(N, 2)`` (shapely's
        ``line_locate_point`` on the path; NaN for a non-finite point)."""
        points = np.asarray(points_xy, dtype=np.float64).reshape(-1, 2)
        s = self.locator.locate(points)
        xy, heading = self.sample(s)
        d = -(points[:, 0] - xy[:, 0]) * np.sin(heading) + (points[:, 1] - xy[:, 1]) * np.cos(heading)
        return s, d

    def may_be_within(self, points_xy: np.ndarray, radius_m: float) -> np.ndarray:
        """``(N,)`` bool, False only where a point ``(N, 2)`` [m] is surely farther than ``radius_m`` from the path
        (a cheap filter before :meth:`project`; non-finite points are False). Conservative: a point within
        ``radius_m`` is always True, since the path's nearest point lies within half a spacing of a sample of the
        locator's tree."""
        points = np.asarray(points_xy, dtype=np.float64).reshape(-1, 2)
        finite = np.isfinite(points).all(axis=1)
        near = np.zeros(len(points), dtype=bool)
        if finite.any():
            locator = self.locator
            bound = radius_m + 0.5 * locator.spacing_m + 1e-9
            distance, _ = locator.tree.query(points[finite], distance_upper_bound=bound)
            near[finite] = np.isfinite(distance)
        return near

    def may_head_across(self, heading_rad: np.ndarray, max_offset_rad: float) -> np.ndarray:
        """``(N,)`` bool, False only where a heading ``(N,)`` [rad] is surely within ``max_offset_rad`` (below pi / 2)
        of the path's heading everywhere along it (a cheap filter before :meth:`project`). Conservative: the path's
        heading at any arc lies between its lowest and highest vertex heading (:meth:`sample` interpolates them), and
        a heading within ``max_offset_rad`` of both ends of a range no wider than twice that is within it of the
        whole range."""
        low, high = float(self.heading.min()), float(self.heading.max())
        if high - low > 2.0 * max_offset_rad or max_offset_rad >= 0.5 * np.pi:
            return np.ones(np.shape(heading_rad), dtype=bool)
        bound = max_offset_rad - 1e-9  # rounding of the interpolated headings
        return (np.abs(wrap_angle(heading_rad - low)) > bound) | (np.abs(wrap_angle(heading_rad - high)) > bound)

    @cached_property
    def segment_curvature(self) -> np.ndarray:
        """``(P - 1,)`` curvature [1/m, left turn positive] of the interpolated heading on each segment."""
        return np.diff(self.heading) / np.maximum(np.diff(self.arc_m), 1e-9)

    @cached_property
    def _curvature_lookup(self) -> Tuple[np.ndarray, np.ndarray]:
        """Breaks and values for :meth:`curvature` as one ``searchsorted`` (it runs at every IDM step): the arc
        lengths plus one just past the end, and 0, the segments' curvatures, the last one again (at the end point
        itself) and 0 (past the end)."""
        kappa = self.segment_curvature
        breaks = np.append(self.arc_m, np.nextafter(self.arc_m[-1], np.inf))
        values = np.concatenate([[0.0], kappa, kappa[-1:], [0.0]])
        return breaks, values

    def curvature(self, s: np.ndarray) -> np.ndarray:
        """Curvature [1/m, left turn positive] of the interpolated heading at arc lengths ``s`` (0 past the ends)."""
        breaks, values = self._curvature_lookup
        return values[np.searchsorted(breaks, s, side="right")]

    def sample(self, s: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """Points ``(..., 2)`` and headings [rad, unwrapped along the path] at arc lengths ``s`` (straight past the
        ends)."""
        s = np.asarray(s, dtype=np.float64)
        clamped = clamp(s, 0.0, self.arc_m[-1])
        x = np.interp(clamped, self.arc_m, self.xy[:, 0])
        y = np.interp(clamped, self.arc_m, self.xy[:, 1])
        heading = np.interp(clamped, self.arc_m, self.heading)
        beyond = s - clamped
        return np.stack([x + beyond * np.cos(heading), y + beyond * np.sin(heading)], -1), heading


def _digest(*arrays: np.ndarray) -> bytes:
    """A digest of arrays' shapes and bytes (what the map geometry is built from)."""
    h = hashlib.blake2b(digest_size=16)
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str((a.dtype.str, a.shape)).encode())
        h.update(a.tobytes())
    return h.digest()


def _read_only(array: np.ndarray) -> np.ndarray:
    array.flags.writeable = False
    return array


class MapGeometry:
    """The parts of a :class:`ScoringMap` that depend only on the map elements, not on the step: lane and
    drivable-area polygons (prepared), padded centre lines and their shapely lines, element ends, connectivity and
    effective speed limits. Built from a :class:`~nuplan_te_planner.scene.MapContext`; its arrays are read-only, so
    that one instance can serve every step whose map is the same (:class:`ScoringMapCache`)."""

    def __init__(self, map_context: MapContext, config: MapConfig = MapConfig()) -> None:
        self.config = config
        lanes = map_context.lanes
        self.num_lanes = len(lanes)
        self.warnings: List[str] = []
        buffered = f"centre lines buffered by {config.lane_half_width_m} m"
        if lanes.polygons is not None:
            self.lane_polygons = _rings_to_polygons(lanes.polygons)
            flat = np.flatnonzero(shapely.area(self.lane_polygons) < MIN_POLYGON_AREA_M2)
            if len(flat):
                self.lane_polygons[flat] = self._buffered_centerlines(lanes, flat)
                self.warnings.append(
                    f"{len(flat)} lane polygons have no area {[lanes.ids[i] for i in flat]}: using their {buffered}"
                )
        else:
            self.lane_polygons = self._buffered_centerlines(lanes, np.arange(len(lanes)))
            if len(lanes):
                self.warnings.append(f"scene has no lane polygons: using {buffered}")
        shapely.prepare(self.lane_polygons)  # point-in-lane tests query with them (see lanes_containing)
        # NaN bounds (an empty polygon) never hold a point
        self.lane_bounds = _read_only(shapely.bounds(self.lane_polygons).reshape(-1, 4))

        drivable = _rings_to_polygons(map_context.drivable_area)
        flat = shapely.area(drivable) < MIN_POLYGON_AREA_M2
        if flat.any():
            drivable = drivable[~flat]
            self.warnings.append(f"ignored {int(flat.sum())} drivable-area rings that have no area")
        if len(drivable) == 0 and len(lanes):
            drivable = self.lane_polygons
        self.drivable_polygons = drivable
        shapely.prepare(self.drivable_polygons)  # they query a tree of the points (see outside_drivable)
        if len(self.drivable_polygons) == 0:
            self.warnings.append("scene has no drivable area and no lanes: drivable-area compliance is not checked")

        self._pad_centerlines(lanes.centerlines)
        self.successors = self._successors(lanes)
        pairs = [(i, j) for i, succ in enumerate(self.successors) for j in succ]
        self.successor_pairs = np.array(pairs, dtype=np.int64).reshape(-1, 2)
        self.speed_limit_mps = self._effective_speed_limits(lanes)
        for array in (self.lane_polygons, self.drivable_polygons, self.successor_pairs, self.speed_limit_mps):
            _read_only(array)

    @staticmethod
    def key(map_context: MapContext, config: MapConfig) -> bytes:
        """What the geometry is built from: the element ids, their geometry, connectivity, kinds and speed limits,
        the drivable-area rings and the config (not the per-step route flags and light states)."""
        lanes = map_context.lanes
        polygons = lanes.polygons
        text = repr((lanes.ids, lanes.successor_ids, lanes.roadblock_ids, polygons is None, config)).encode()
        arrays = [np.frombuffer(text, dtype=np.uint8), lanes.centerlines.points_xy, lanes.centerlines.starts]
        arrays += [lanes.is_connector, lanes.speed_limit_mps]
        if polygons is not None:
            arrays += [polygons.points_xy, polygons.starts]
        arrays += [map_context.drivable_area.points_xy, map_context.drivable_area.starts]
        return _digest(*arrays)

    def _buffered_centerlines(self, lanes, indices: np.ndarray) -> np.ndarray:
        """Lane polygons for ``indices`` from their centre lines (a point for a one-point line), buffered."""
        lines = [
            shapely.LineString(lanes.centerlines.element(i))
            if lanes.centerlines.lengths[i] > 1
            else shapely.Point(lanes.centerlines.element(i)[0])
            for i in indices
        ]
        return shapely.buffer(np.array(lines, dtype=object), self.config.lane_half_width_m, cap_style="flat")

    def centerline_locator(self, lane: int) -> PolylineLocator:
        """Lane ``lane``'s centre line as a :class:`~nuplan_te_planner.scoring.geometry.PolylineLocator` (built on
        first use, then kept with the geometry: consecutive steps share it)."""
        locator = self._centerline_locators.get(lane)
        if locator is None:
            count = max(int(self.centerline_counts[lane]), 2)
            locator = self._centerline_locators[lane] = PolylineLocator(self.centerline_points[lane, :count])
        return locator

    def _pad_centerlines(self, centerlines: PolylineSet) -> None:
        e = len(centerlines)
        counts = centerlines.lengths if e else np.zeros(0, np.int64)
        width = int(counts.max()) if e else 1
        padded = np.zeros((e, max(width, 2), 2))
        if e:
            index = np.arange(width)[None, :]
            take = np.minimum(index, counts[:, None] - 1) + centerlines.starts[:-1, None]
            padded[:, :width] = centerlines.points_xy[take]
            if width == 1:
                padded[:, 1] = padded[:, 0]
        self.centerline_points = _read_only(padded)
        self.centerline_counts = _read_only(np.maximum(counts, 1))
        self._centerline_locators: Dict[int, PolylineLocator] = {}
        self.centerline_lines = _read_only(
            shapely.linestrings(centerlines.points_xy, indices=centerlines.element_index)
            if e and (counts >= 2).all()
            else np.array([shapely.LineString(padded[i, : max(counts[i], 2)]) for i in range(e)], dtype=object)
        )
        first_seg = padded[:, 1] - padded[:, 0] if e else np.zeros((0, 2))
        last = padded[np.arange(e), self.centerline_counts - 1] if e else np.zeros((0, 2))
        before_last = padded[np.arange(e), np.maximum(self.centerline_counts - 2, 0)] if e else np.zeros((0, 2))
        self.start_xy = _read_only(padded[:, 0].copy() if e else np.zeros((0, 2)))
        self.end_xy = _read_only(last)
        self.start_heading = _read_only(np.arctan2(first_seg[:, 1], first_seg[:, 0]))
        self.end_heading = _read_only(np.arctan2(last[:, 1] - before_last[:, 1], last[:, 0] - before_last[:, 0]))

    def _successors(self, lanes) -> List[np.ndarray]:
        e = self.num_lanes
        if lanes.successor_ids is not None:
            position = {lane_id: i for i, lane_id in enumerate(lanes.ids)}
            return [
                _read_only(np.array([position[s] for s in succ if s in position], dtype=np.int64))
                for succ in lanes.successor_ids
            ]
        if e == 0:
            return []
        gap = np.linalg.norm(self.end_xy[:, None, :] - self.start_xy[None, :, :], axis=-1)
        turn = np.abs(principal_value(self.start_heading[None, :] - self.end_heading[:, None]))
        linked = (gap <= self.config.successor_gap_m) & (turn <= self.config.successor_heading_rad)
        np.fill_diagonal(linked, False)
        return [_read_only(np.flatnonzero(row)) for row in linked]

    def _effective_speed_limits(self, lanes) -> np.ndarray:
        """nuPlan's rule: a lane's own limit; a lane connector takes the largest limit of its incoming and outgoing
        lanes (its own where it has no neighbours). NaN = unknown (no speed-limit violation is counted there)."""
        own = lanes.speed_limit_mps.copy()
        if self.num_lanes == 0:
            return own
        neighbours: List[List[int]] = [[] for _ in range(self.num_lanes)]
        for i, succ in enumerate(self.successors):
            for j in succ:
                neighbours[i].append(int(j))
                neighbours[int(j)].append(i)
        out = own.copy()
        for i in np.flatnonzero(lanes.is_connector):
            limits = own[neighbours[i]] if neighbours[i] else own[[i]]
            out[i] = np.nan if np.isnan(limits).any() or len(limits) == 0 else limits.max()
        return out


class ScoringMapCache:
    """The :class:`MapGeometry` of the last ``size`` distinct maps, keyed by :meth:`MapGeometry.key`: consecutive
    planning steps (0.1 s apart) mostly see the same map elements, and then share one geometry; the per-step parts
    (route path, red lights) are built for every step. A step with a changed element, id or config builds anew."""

    def __init__(self, size: int = 4) -> None:
        self.size = int(size)
        self._entries: OrderedDict[bytes, MapGeometry] = OrderedDict()
        self.hits = 0
        self.misses = 0

    def get(self, scene: Scene, config: MapConfig = MapConfig()) -> ScoringMap:
        key = MapGeometry.key(scene.map, config)
        geometry = self._entries.get(key)
        if geometry is None:
            self.misses += 1
            geometry = self._entries[key] = MapGeometry(scene.map, config)
            while len(self._entries) > self.size:
                self._entries.popitem(last=False)
        else:
            self.hits += 1
            self._entries.move_to_end(key)
        return ScoringMap(scene, config, geometry)


class ScoringMap:
    """Lane polygons and trees, the drivable area, connectivity, speed limits, the route path and red lights.

    :param geometry: the map's :class:`MapGeometry` when the caller has it (:class:`ScoringMapCache`); built here
        otherwise. The route path and the red-light boxes are the step's (the ego's pose, route flags, lights).
    """

    def __init__(self, scene: Scene, config: MapConfig = MapConfig(), geometry: Optional[MapGeometry] = None) -> None:
        self.config = config
        self.lanes = scene.map.lanes
        self.geometry = geometry if geometry is not None else MapGeometry(scene.map, config)
        g = self.geometry
        self.num_lanes = g.num_lanes
        self.lane_polygons = g.lane_polygons
        self.drivable_polygons = g.drivable_polygons
        self.centerline_points = g.centerline_points
        self.centerline_counts = g.centerline_counts
        self.centerline_lines = g.centerline_lines
        self.successors = g.successors
        self.speed_limit_mps = g.speed_limit_mps
        self._start_xy, self._start_heading = g.start_xy, g.start_heading
        self.warnings: List[str] = list(g.warnings)
        self.route_path = self._route_path(scene)
        if self.route_path is None:
            self.warnings.append("no route lane found near the ego: progress is measured along the ego's heading")
        self.red_light_corners = self._red_light_boxes()

    def successor_pairs(self) -> np.ndarray:
        """``(K, 2)`` (element, successor) index pairs."""
        return self.geometry.successor_pairs

    # ----------------------------------------------------------------------------------------------- lanes
    def lanes_containing(self, points_xy: np.ndarray) -> np.ndarray:
        """``(N, E)`` bool: point ``n`` lies in (or on the boundary of) lane polygon ``e`` (shapely's ``intersects``).

        The lanes' bounding boxes pick the candidate pairs, shapely's ``intersects_xy`` on the prepared polygons
        decides them: no shapely Point is made (making the ~3,700 points of a step's candidates cost more than the
        test; an STRtree of them, as before, gives the same pairs)."""
        points = np.asarray(points_xy, dtype=np.float64).reshape(-1, 2)
        inside = np.zeros((len(points), self.num_lanes), dtype=bool)
        if self.num_lanes == 0 or len(points) == 0:
            return inside
        finite = np.isfinite(points).all(axis=1)
        if not finite.any():
            return inside
        bounds = self.geometry.lane_bounds  # (E, 4) min x, min y, max x, max y
        low, high = points[finite].min(axis=0), points[finite].max(axis=0)
        # the lanes whose boxes meet the points' box (a large map's far lanes cost nothing), then point by lane
        lanes = np.flatnonzero(
            (bounds[:, 0] <= high[0]) & (bounds[:, 2] >= low[0]) & (bounds[:, 1] <= high[1]) & (bounds[:, 3] >= low[1])
        )
        box = bounds[lanes]
        x, y = points[:, 0, None], points[:, 1, None]
        point_idx, near_idx = np.nonzero((x >= box[:, 0]) & (x <= box[:, 2]) & (y >= box[:, 1]) & (y <= box[:, 3]))
        lane_idx = lanes[near_idx]
        hit = shapely.intersects_xy(self.lane_polygons[lane_idx], points[point_idx, 0], points[point_idx, 1])
        inside[point_idx[hit], lane_idx[hit]] = True
        return inside

    def arc_length_on_lanes(
        self, points_xy: np.ndarray, lane_index: np.ndarray, geometries: Optional[np.ndarray] = None
    ) -> np.ndarray:
        """Arc length [m] of the closest centre-line point of lane ``lane_index[n]`` to point ``n`` (0 where -1),
        as nuPlan's ``baseline_path.linestring.project``: shapely's, and for a lane of many vertices with many
        points on it its :class:`~nuplan_te_planner.scoring.geometry.PolylineLocator` (the same result).

        :param geometries: the same points as shapely Points, when the caller already has them.
        """
        points = np.asarray(points_xy, dtype=np.float64).reshape(-1, 2)
        lanes = np.asarray(lane_index).reshape(-1)
        s = np.zeros(len(points))
        if self.num_lanes == 0 or len(points) == 0 or not (lanes >= 0).any():
            return s
        segments = self.centerline_counts - 1
        points_on = np.bincount(lanes[lanes >= 0], minlength=self.num_lanes)
        windowed = (segments >= PolylineLocator.WINDOWED_MIN_SEGMENTS) & (
            points_on * segments >= PolylineLocator.WINDOWED_MIN_TESTS
        )
        direct = (lanes >= 0) & ~windowed[np.maximum(lanes, 0)]
        if direct.any():
            at = shapely.points(points[direct]) if geometries is None else np.asarray(geometries).reshape(-1)[direct]
            s[direct] = shapely.line_locate_point(self.centerline_lines[lanes[direct]], at)
        for lane in np.flatnonzero(windowed):  # the few long lanes many points are on, each vectorised
            on_lane = lanes == lane
            s[on_lane] = self.geometry.centerline_locator(int(lane)).locate(points[on_lane], windowed=True)
        return s

    def lane_heading_at(self, points_xy: np.ndarray, lane_index: np.ndarray) -> np.ndarray:
        """Heading [rad] of lane ``lane_index[n]``'s centre line at its point closest to point ``n``."""
        points = np.asarray(points_xy, dtype=np.float64).reshape(-1, 2)
        lanes = np.maximum(np.asarray(lane_index).reshape(-1), 0)
        line = self.centerline_points[lanes]
        seg = np.diff(line, axis=1)
        valid = np.arange(seg.shape[1])[None, :] < (self.centerline_counts[lanes][:, None] - 1)
        rel = points[:, None, :] - line[:, :-1]
        frac = clamp((rel * seg).sum(-1) / np.maximum((seg**2).sum(-1), 1e-12), 0.0, 1.0)
        dist2 = np.where(valid, ((rel - frac[..., None] * seg) ** 2).sum(-1), np.inf)
        best = np.argmin(dist2, axis=1)
        chosen = seg[np.arange(len(points)), best]
        return np.arctan2(chosen[:, 1], chosen[:, 0])

    # ---------------------------------------------------------------------------------------- drivable area
    def outside_drivable(
        self, points_xy: np.ndarray, tolerance_m: float, geometries: Optional[np.ndarray] = None
    ) -> np.ndarray:
        """``(N,)`` bool: the point is farther than ``tolerance_m`` from every drivable-area polygon."""
        points = np.asarray(points_xy, dtype=np.float64).reshape(-1, 2)
        far = np.ones(len(points), dtype=bool)
        if len(self.drivable_polygons) == 0:
            return np.zeros(len(points), dtype=bool)
        if len(points):
            geometries = shapely.points(points) if geometries is None else geometries
            # prepared polygons querying a tree of the points: 4-5x faster than a nearest-polygon query per point
            tree = shapely.STRtree(geometries)
            _, near = tree.query(self.drivable_polygons, predicate="dwithin", distance=tolerance_m)
            far[near] = False
        return far

    # ------------------------------------------------------------------------------------------ route path
    def _start_lane(self, scene: Scene) -> Optional[int]:
        """The lane the route path starts in, among the lanes that contain the ego's rear axle or whose centre line
        is within ``start_lane_search_m`` of it and whose direction is within ``start_lane_heading_rad`` of the
        ego's: a lane on the route before one off it (as PDM-Closed, the path does not leave the route while a
        route lane is near: an ego that drifts to the outside of a junction turn stays on the turn rather than on
        the straight connector it overlaps), then a lane that contains the rear axle, then the smallest offset from
        the centre line."""
        if self.num_lanes == 0:
            return None
        pose = scene.ego.current_pose
        point = pose[None, :2]
        containing = self.lanes_containing(point)[0]
        distance_m = shapely.distance(self.centerline_lines, shapely.Point(pose[0], pose[1]))
        near = distance_m <= self.config.start_lane_search_m
        candidates = np.flatnonzero(containing | near)
        if len(candidates) == 0:
            return None
        heading = self.lane_heading_at(np.repeat(point, len(candidates), 0), candidates)
        aligned = np.abs(principal_value(heading - pose[2])) <= self.config.start_lane_heading_rad
        candidates = candidates[aligned]
        if len(candidates) == 0:
            return None
        s = self.arc_length_on_lanes(np.repeat(point, len(candidates), 0), candidates)
        nearest = shapely.get_coordinates(shapely.line_interpolate_point(self.centerline_lines[candidates], s))
        offset = np.linalg.norm(nearest - point, axis=1)
        order = np.lexsort((offset, ~containing[candidates], ~self.lanes.on_route[candidates]))
        return int(candidates[order[0]])

    def lanes_beside_route(
        self, point_xy: np.ndarray, offset_range_m: Tuple[float, float], max_heading_rad: float, abeam_m: float = 2.0
    ) -> Tuple[np.ndarray, Tuple[str, ...]]:
        """The route lanes beside the route path's own: their centre lines' signed lateral offsets [m, left
        positive] from the path at the ego, and their lane ids. Lanes (not connectors) on the route, not on the
        path, whose closest centre-line point to the ego's rear axle ``point_xy`` (global) lies within ``abeam_m``
        of the ego's arc along the path (beside it, not ahead or behind), ``offset_range_m`` (min, max) to the
        side, and heading within ``max_heading_rad`` of the path's there (the same direction). At most one each
        side, the nearest; ``(0,)`` to ``(2,)`` offsets, the left one first. Empty without a route path."""
        path = self.route_path
        if path is None or self.num_lanes == 0:
            return np.zeros(0), ()
        low, high = offset_range_m
        point = np.asarray(point_xy, dtype=np.float64).reshape(-1)[:2]
        near = shapely.distance(self.centerline_lines, shapely.Point(point[0], point[1])) <= high + abeam_m
        candidates = np.flatnonzero(near & self.lanes.on_route & ~self.lanes.is_connector)
        candidates = candidates[~np.isin(candidates, path.lane_index)]
        if len(candidates) == 0:
            return np.zeros(0), ()
        points = np.repeat(point[None], len(candidates), 0)
        s_lane = self.arc_length_on_lanes(points, candidates)
        nearest = shapely.get_coordinates(shapely.line_interpolate_point(self.centerline_lines[candidates], s_lane))
        lane_heading = self.lane_heading_at(nearest, candidates)
        s_nearest, d = path.project(nearest)
        s_ego, _ = path.project(point[None])
        _, path_heading = path.sample(s_nearest)
        beside = (
            (np.abs(s_nearest - s_ego[0]) <= abeam_m)
            & (np.abs(d) >= low)
            & (np.abs(d) <= high)
            & (np.abs(principal_value(lane_heading - path_heading)) <= max_heading_rad)
        )
        chosen = []
        for side in (beside & (d > 0), beside & (d < 0)):  # the left lane, then the right one
            if side.any():
                index = np.flatnonzero(side)
                chosen.append(int(index[np.argmin(np.abs(d[index]))]))
        return d[chosen], tuple(str(self.lanes.ids[candidates[k]]) for k in chosen)

    def lanes_following(self, lane_id: Optional[str], hops: int = 2) -> Tuple[str, ...]:
        """The ids of lane ``lane_id`` and of the lanes that follow it within ``hops`` successor links (a lane
        beside the ego is cut into segments along the road: a lane change begun into one goes on into the next);
        ``()`` for None or an id the map does not hold."""
        position = {str(k): i for i, k in enumerate(self.lanes.ids)} if lane_id is not None else {}
        if lane_id not in position:
            return ()
        reached, frontier = {position[lane_id]}, [position[lane_id]]
        for _ in range(hops):
            frontier = [int(j) for i in frontier for j in self.successors[i] if int(j) not in reached]
            reached.update(frontier)
        return tuple(str(self.lanes.ids[i]) for i in sorted(reached))

    def _route_path(self, scene: Scene) -> Optional[ReferencePath]:
        start = self._start_lane(scene)
        if start is None:
            return None
        chain = [start]
        length = 0.0
        visited = {start}
        while length < self.config.path_length_m + 100.0:
            line = self.centerline_points[chain[-1], : self.centerline_counts[chain[-1]]]
            length += float(np.linalg.norm(np.diff(line, axis=0), axis=1).sum())
            nexts = [int(j) for j in self.successors[chain[-1]] if int(j) not in visited]
            if not nexts:
                break
            on_route = [j for j in nexts if self.lanes.on_route[j]]
            chosen = (on_route or nexts)[0]
            chain.append(chosen)
            visited.add(chosen)
        pieces, owners = [], []
        for k, lane in enumerate(chain):
            line = self.centerline_points[lane, : self.centerline_counts[lane]]
            if k > 0 and len(pieces) and np.linalg.norm(line[0] - pieces[-1][-1]) < 1e-6:
                line = line[1:]
            pieces.append(line)
            owners.append(np.full(len(line), lane))
        xy = np.concatenate(pieces)
        owner = np.concatenate(owners)
        step = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        keep = np.concatenate([[True], step > 1e-6])
        xy, owner = xy[keep], owner[keep]
        if len(xy) < 2:
            return None
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
        seg = np.diff(xy, axis=0)
        segment_heading = np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))
        heading = np.concatenate(
            [segment_heading[:1], 0.5 * (segment_heading[:-1] + segment_heading[1:]), segment_heading[-1:]]
        )
        red = []
        for k in range(1, len(chain)):
            lane = chain[k]
            if self.lanes.is_connector[lane] and self.lanes.traffic_light[lane] == TrafficLightStatus.RED:
                first = int(np.flatnonzero(owner == lane)[0])
                red.append(float(arc[max(first - 1, 0)]))  # the junction point belongs to the previous lane
        return ReferencePath(xy, arc, heading, owner, self.speed_limit_mps[owner], np.array(red))

    def _red_light_boxes(self) -> np.ndarray:
        """``(R, 4, 2)`` boxes at the entry of every red lane connector on the route (obstacles for the scorer)."""
        red = (
            np.flatnonzero(
                self.lanes.is_connector & self.lanes.on_route & (self.lanes.traffic_light == TrafficLightStatus.RED)
            )
            if self.num_lanes
            else np.zeros(0, np.int64)
        )
        if len(red) == 0:
            return np.zeros((0, 4, 2))
        length = self.config.red_light_box_length_m
        heading = self._start_heading[red]
        direction = np.stack([np.cos(heading), np.sin(heading)], -1)
        center = self._start_xy[red] + direction * (length / 2.0)
        return box_corners(
            center, heading, np.full(len(red), length), np.full(len(red), 2 * self.config.lane_half_width_m)
        )
