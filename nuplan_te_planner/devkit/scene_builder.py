"""nuPlan's ``PlannerInput`` + map API -> :class:`~nuplan_te_planner.scene.Scene` (global frame, metres, seconds).

What it reads, as GameFormer-Planner's ``observation_adapter`` does:

* **Ego**: the history buffer's ego states at the rear axle. The scene's time axis is the current time minus
  ``k * 0.1 s`` for ``k = 20 .. 0``; each step takes the buffer state nearest in time (the buffer is at 0.1 s in a
  nuPlan simulation, 0.05 s where a scenario is not subsampled; a short buffer repeats its oldest state, which the
  feature builder then sees as a standing start, like the devkit's padding).
* **Agents**: every tracked object of those steps, by track token. Vehicles, pedestrians and bicycles are agents for
  the model; cones, barriers, signs and generic objects become ``STATIC_OBJECT`` (the scorer's obstacles only). Each
  observation object is read once (consecutive steps share 20 of their 21) and its agents kept for later steps.
* **Map**: ``get_proximal_map_objects`` within ``query_radius_m`` (a square patch, as the devkit's vector-map
  builders query) for lanes, lane connectors and crosswalks; within ``drivable_radius_m`` for the drivable area the
  scorer checks (nuPlan's DRIVABLE_AREA layer: road segments, intersections, generic drivable areas, car parks) and
  stop lines. Lane geometry is cached per map object id, so a step only pays for the spatial query. On nuPlan's own
  ``NuPlanMap`` that query runs on an STRtree of each layer's geometries, built once per map
  (:class:`ProximityIndex`): the same objects in the same order as ``get_proximal_map_objects``, without the two
  copies of the layer's GeoDataFrame that it makes per layer and call (most of a step's map time). Any other map API
  (a wrapper, a test double) is queried through its own method.
* **Route**: ``on_route`` marks lanes whose roadblock is one of the route's roadblock (connector) ids (the planner
  repairs the route at its first step, :meth:`SceneBuilder.set_route`); traffic light states come from
  ``traffic_light_data`` by lane connector id.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import shapely

from nuplan_te_planner.devkit import require_devkit

require_devkit()

from nuplan.common.actor_state.ego_state import EgoState  # noqa: E402
from nuplan.common.actor_state.state_representation import Point2D  # noqa: E402
from nuplan.common.actor_state.tracked_objects_types import TrackedObjectType  # noqa: E402
from nuplan.common.maps.abstract_map import AbstractMap, MapObject  # noqa: E402
from nuplan.common.maps.maps_datatypes import SemanticMapLayer, TrafficLightStatusData  # noqa: E402
from nuplan.common.maps.nuplan_map.nuplan_map import NuPlanMap  # noqa: E402
from nuplan.planning.simulation.history.simulation_history_buffer import SimulationHistoryBuffer  # noqa: E402
from nuplan.planning.simulation.observation.observation_type import DetectionsTracks  # noqa: E402

from nuplan_te_planner.scene import (  # noqa: E402
    AgentsHistory,
    AgentType,
    EgoHistory,
    LaneSet,
    MapContext,
    PolylineSet,
    Scene,
    TrafficLightStatus,
)

logger = logging.getLogger(__name__)

#: nuPlan tracked-object type -> :class:`AgentType`.
AGENT_TYPE_OF: Dict[TrackedObjectType, AgentType] = {
    TrackedObjectType.VEHICLE: AgentType.VEHICLE,
    TrackedObjectType.PEDESTRIAN: AgentType.PEDESTRIAN,
    TrackedObjectType.BICYCLE: AgentType.BICYCLE,
    TrackedObjectType.TRAFFIC_CONE: AgentType.STATIC_OBJECT,
    TrackedObjectType.BARRIER: AgentType.STATIC_OBJECT,
    TrackedObjectType.CZONE_SIGN: AgentType.STATIC_OBJECT,
    TrackedObjectType.GENERIC_OBJECT: AgentType.STATIC_OBJECT,
}

_LANE_LAYERS = (SemanticMapLayer.LANE, SemanticMapLayer.LANE_CONNECTOR)
#: The drivable area the scorer checks on a map API other than ``NuPlanMap``. nuPlan's DRIVABLE_AREA (what its
#: ``drivable_area_compliance`` measures) is the union of road segments, intersections, generic drivable areas and car
#: parks, which ``get_proximal_map_objects`` cannot query; roadblocks and roadblock connectors stand in for the road
#: segments there. On a ``NuPlanMap`` the DRIVABLE_AREA layer itself is read (:meth:`ProximityIndex.drivable_rings`).
_DRIVABLE_LAYERS = (
    SemanticMapLayer.ROADBLOCK,
    SemanticMapLayer.ROADBLOCK_CONNECTOR,
    SemanticMapLayer.INTERSECTION,
    SemanticMapLayer.CARPARK_AREA,
)


def _ring(polygon: object) -> np.ndarray:
    """``(P, 2)`` exterior ring of a shapely polygon (the largest part of a multipolygon)."""
    if getattr(polygon, "geom_type", "") == "MultiPolygon":
        polygon = max(polygon.geoms, key=lambda p: p.area)
    return np.asarray(polygon.exterior.coords, dtype=np.float64)[:, :2]


class _LaneRecord:
    """The per-id geometry of one lane or lane connector (cached)."""

    __slots__ = ("id", "centerline", "polygon", "speed_limit_mps", "roadblock_id", "successors", "is_connector")

    def __init__(self, lane: object, is_connector: bool) -> None:
        self.id = str(lane.id)
        self.centerline = np.array([[s.x, s.y] for s in lane.baseline_path.discrete_path], dtype=np.float64)
        self.polygon = _ring(lane.polygon)
        limit = lane.speed_limit_mps
        self.speed_limit_mps = float(limit) if limit is not None else float("nan")
        self.roadblock_id = str(lane.get_roadblock_id())
        self.successors = tuple(str(edge.id) for edge in lane.outgoing_edges)
        self.is_connector = is_connector


class ProximityIndex:
    """``NuPlanMap.get_proximal_map_objects`` on STRtrees: per layer, the geometries and ``fid`` column of the map's
    vector layer are read once; a query returns the map objects whose geometry intersects the square patch of half
    side ``radius`` around ``point``, in the layer's row order, through ``map_api.get_map_object`` (nuPlan's own
    object cache), exactly what ``get_proximal_map_objects`` returns (``tests/test_devkit_adapter.py`` compares)."""

    def __init__(self, map_api: NuPlanMap) -> None:
        self.map_api = map_api
        self._layers: Dict[SemanticMapLayer, Tuple[shapely.STRtree, np.ndarray]] = {}
        self._drivable: Optional[Tuple[shapely.STRtree, np.ndarray, Dict[int, np.ndarray]]] = None

    def _layer(self, layer: SemanticMapLayer) -> Tuple[shapely.STRtree, np.ndarray]:
        entry = self._layers.get(layer)
        if entry is None:
            frame = self.map_api._get_vector_map_layer(layer)  # the devkit's cached GeoDataFrame of the layer
            geometries = np.asarray(frame["geometry"].values, dtype=object)
            entry = self._layers[layer] = (shapely.STRtree(geometries), frame["fid"].to_numpy())
        return entry

    def drivable_rings(self, point: Point2D, radius: float) -> List[np.ndarray]:
        """Exterior rings ``(P, 2)`` of nuPlan's DRIVABLE_AREA polygons (road segments, intersections, generic drivable
        areas, car parks: the layer its ``drivable_area_compliance`` reads) that meet the square patch of half side
        ``radius`` around ``point``, in the layer's row order (each ring computed once per map)."""
        if self._drivable is None:
            frame = self.map_api._get_vector_map_layer(SemanticMapLayer.DRIVABLE_AREA)
            geometries = np.asarray(frame["geometry"].values, dtype=object)
            self._drivable = (shapely.STRtree(geometries), geometries, {})
        tree, geometries, rings = self._drivable
        patch = shapely.box(point.x - radius, point.y - radius, point.x + radius, point.y + radius)
        out = []
        for row in np.sort(tree.query(patch, predicate="intersects")):
            ring = rings.get(row)
            if ring is None:
                ring = rings[row] = _ring(geometries[row])
            out.append(ring)
        return out

    def query(
        self, point: Point2D, radius: float, layers: Sequence[SemanticMapLayer]
    ) -> Dict[SemanticMapLayer, List[MapObject]]:
        patch = shapely.box(point.x - radius, point.y - radius, point.x + radius, point.y + radius)
        found: Dict[SemanticMapLayer, List[MapObject]] = {}
        for layer in layers:
            tree, fids = self._layer(layer)
            rows = np.sort(tree.query(patch, predicate="intersects"))
            found[layer] = [self.map_api.get_map_object(fid, layer) for fid in fids[rows]]
        return found


#: Observations whose agents :class:`SceneBuilder` keeps read (two history buffers' worth).
_OBSERVATION_CACHE_SIZE = 64


@dataclass(frozen=True)
class _ObservedAgents:
    """The agents of one ``DetectionsTracks``: track tokens, core agent types, box centres ``(n, 3)`` [m, rad],
    velocities ``(n, 2)`` [m/s] and sizes ``(n, 2)`` [m] (global frame), and how many repeated tokens were dropped."""

    tokens: Tuple[str, ...]
    kinds: Tuple[int, ...]
    pose: np.ndarray
    velocity: np.ndarray
    size: np.ndarray
    repeated: int


class SceneBuilder:
    """Builds the :class:`Scene` of each planning step from nuPlan's inputs; one per simulation (it caches the map).

    :param map_api: the scenario's map. :param route_roadblock_ids: the route (roadblock / roadblock connector ids).
    :param query_radius_m: half side of the square patch for lanes and crosswalks (GameFormer-Planner: 60 m).
    :param drivable_radius_m: half side of the patch for the drivable area and stop lines (covers the scorer's
        horizon at motorway speed).
    :param history_steps: scene steps (21: 2 s of past and the present, what GameFormer reads).
    :param dt_s: step of the scene's time axis.
    """

    def __init__(
        self,
        map_api: AbstractMap,
        route_roadblock_ids: Sequence[str],
        query_radius_m: float = 60.0,
        drivable_radius_m: float = 110.0,
        history_steps: int = 21,
        dt_s: float = 0.1,
    ) -> None:
        self.map_api = map_api
        self.set_route(route_roadblock_ids)
        self.query_radius_m = float(query_radius_m)
        self.drivable_radius_m = float(drivable_radius_m)
        self.history_steps = int(history_steps)
        self.dt_s = float(dt_s)
        self._lanes: Dict[str, _LaneRecord] = {}
        self._rings: Dict[Tuple[int, str], np.ndarray] = {}
        self._index: Optional[ProximityIndex] = None
        self._observations: Dict[int, Tuple[object, _ObservedAgents]] = {}

    def proximal_map_objects(
        self, point: Point2D, radius: float, layers: Sequence[SemanticMapLayer]
    ) -> Dict[SemanticMapLayer, List[MapObject]]:
        """``get_proximal_map_objects`` of the current ``map_api`` (:class:`ProximityIndex` for a ``NuPlanMap``)."""
        index = self._proximity_index()
        if index is None:
            return self.map_api.get_proximal_map_objects(point, radius, list(layers))
        return index.query(point, radius, layers)

    def _proximity_index(self) -> Optional[ProximityIndex]:
        """The STRtree index of a ``NuPlanMap`` (built once per map); None for any other map API."""
        if not isinstance(self.map_api, NuPlanMap):
            return None
        if self._index is None or self._index.map_api is not self.map_api:
            self._index = ProximityIndex(self.map_api)
        return self._index

    def drivable_rings(self, point: Point2D, radius: float) -> List[np.ndarray]:
        """The drivable-area rings around ``point``: nuPlan's DRIVABLE_AREA layer on a ``NuPlanMap``, else the
        polygons of :data:`_DRIVABLE_LAYERS`."""
        index = self._proximity_index()
        if index is not None:
            return index.drivable_rings(point, radius)
        wide = self.map_api.get_proximal_map_objects(point, radius, list(_DRIVABLE_LAYERS))
        return [r for layer in _DRIVABLE_LAYERS for r in self._rings_of(layer, wide)]

    def set_route(self, route_roadblock_ids: Sequence[str]) -> None:
        """Replace the route (e.g. by its repair, :mod:`nuplan_te_planner.route`); later scenes use it."""
        self.route_roadblock_ids = tuple(str(r) for r in route_roadblock_ids)
        self._route = frozenset(self.route_roadblock_ids)

    # ------------------------------------------------------------------------------------------------ entry
    def build(
        self,
        history: SimulationHistoryBuffer,
        traffic_light_data: Optional[Sequence[TrafficLightStatusData]] = None,
        iteration: int = 0,
    ) -> Scene:
        """The scene at the buffer's current state. :raises ValueError: on an empty history buffer."""
        ego_states: List[EgoState] = list(history.ego_states)
        observations = list(history.observations)
        if not ego_states or len(ego_states) != len(observations):
            raise ValueError(
                f"the history buffer must hold matching ego states and observations, got {len(ego_states)} "
                f"and {len(observations)}"
            )
        buffer_time_s = np.array([s.time_point.time_s for s in ego_states], dtype=np.float64)
        picks = self._time_picks(buffer_time_s)
        ego = self._ego([ego_states[i] for i in picks], buffer_time_s[-1])
        agents = self.agents_history([observations[i] for i in picks])
        current = ego_states[-1].rear_axle
        map_context = self.map_context(np.array([current.x, current.y]), traffic_light_data or ())
        return Scene(ego, agents, map_context, self.route_roadblock_ids, iteration=iteration)

    def _time_picks(self, buffer_time_s: np.ndarray) -> np.ndarray:
        """Buffer index nearest to each scene time ``now - k dt``, oldest first."""
        wanted = buffer_time_s[-1] - self.dt_s * np.arange(self.history_steps - 1, -1, -1)
        right = np.clip(np.searchsorted(buffer_time_s, wanted), 1, len(buffer_time_s) - 1)
        if len(buffer_time_s) == 1:
            return np.zeros(self.history_steps, dtype=np.int64)
        left = right - 1
        nearer_left = np.abs(wanted - buffer_time_s[left]) <= np.abs(buffer_time_s[right] - wanted)
        return np.where(nearer_left, left, right)

    # ------------------------------------------------------------------------------------------------ ego
    def _ego(self, states: List[EgoState], now_s: float) -> EgoHistory:
        """Rear-axle history on the scene's time axis (repeated picks of a short buffer keep their pose)."""
        pose = np.array([[s.rear_axle.x, s.rear_axle.y, s.rear_axle.heading] for s in states])
        velocity = np.array([s.dynamic_car_state.rear_axle_velocity_2d.array for s in states], dtype=np.float64)
        acceleration = np.array([s.dynamic_car_state.rear_axle_acceleration_2d.array for s in states], dtype=np.float64)
        steering = np.array([s.tire_steering_angle for s in states], dtype=np.float64)
        time_s = now_s - self.dt_s * np.arange(len(states) - 1, -1, -1)
        return EgoHistory(time_s, pose, velocity, acceleration, steering)

    # ------------------------------------------------------------------------------------------------ agents
    def agents_history(self, observations: List[object]) -> AgentsHistory:
        """Per-step ``DetectionsTracks`` -> every tracked object over those steps, by track token (global frame).

        Each observation is read once (:meth:`_observed_agents`, cached by object): consecutive steps share all but
        one of their 21 observations."""
        steps = len(observations)
        per_step = [self._observed_agents(observation) for observation in observations]
        repeated = sum(record.repeated for record in per_step)
        if repeated:
            logger.warning("%d tracked objects repeat an earlier track token of their step: kept the first", repeated)
        # every (step, agent) row of the window, then one column per track token in order of first appearance
        lengths = np.array([len(record.tokens) for record in per_step], dtype=np.int64)
        row_tokens = np.array([token for record in per_step for token in record.tokens], dtype=object)
        row_kinds = np.array([kind for record in per_step for kind in record.kinds], dtype=np.int64)
        if len(row_tokens):
            _, first_row, row_unique = np.unique(row_tokens, return_index=True, return_inverse=True)
            order = np.argsort(first_row)  # unique tokens by first appearance
            column_of_unique = np.empty(len(order), dtype=np.int64)
            column_of_unique[order] = np.arange(len(order))
            row_column = column_of_unique[row_unique.reshape(-1)]
            first_rows = first_row[order]
        else:
            row_column = first_rows = np.zeros(0, dtype=np.int64)
        a = len(first_rows)
        row_step = np.repeat(np.arange(steps), lengths)
        observed = np.zeros((steps, a), dtype=bool)
        pose = np.full((steps, a, 3), np.nan)
        velocity = np.full((steps, a, 2), np.nan)
        size = np.full((steps, a, 2), np.nan)
        if len(row_column):
            observed[row_step, row_column] = True
            pose[row_step, row_column] = np.concatenate([r.pose for r in per_step if r.tokens])
            velocity[row_step, row_column] = np.concatenate([r.velocity for r in per_step if r.tokens])
            size[row_step, row_column] = np.concatenate([r.size for r in per_step if r.tokens])
        return AgentsHistory(tuple(row_tokens[first_rows]), row_kinds[first_rows], observed, pose, velocity, size)

    def _observed_agents(self, observation: object) -> _ObservedAgents:
        """The agents of one observation (the first object of each track token), read once per observation object."""
        cached = self._observations.get(id(observation))
        if cached is not None and cached[0] is observation:
            return cached[1]
        if not isinstance(observation, DetectionsTracks):
            raise ValueError(f"TE planner observes DetectionsTracks, got {type(observation).__name__}")
        objects = [o for o in observation.tracked_objects.tracked_objects if o.tracked_object_type in AGENT_TYPE_OF]
        first = {id(o) for o in {o.track_token: o for o in objects[::-1]}.values()}  # the first of each token
        repeated = len(objects) - len(first)
        if repeated:
            objects = [o for o in objects if id(o) in first]
        record = _ObservedAgents(
            tokens=tuple(o.track_token for o in objects),
            kinds=tuple(int(AGENT_TYPE_OF[o.tracked_object_type]) for o in objects),
            pose=np.array([[o.center.x, o.center.y, o.center.heading] for o in objects], dtype=np.float64),
            velocity=np.array(
                [
                    [o.velocity.x, o.velocity.y] if hasattr(o, "velocity") and o.velocity is not None else [0.0, 0.0]
                    for o in objects
                ],
                dtype=np.float64,
            ),
            size=np.array([[o.box.length, o.box.width] for o in objects], dtype=np.float64),
            repeated=repeated,
        )
        if len(self._observations) >= _OBSERVATION_CACHE_SIZE:
            self._observations.pop(next(iter(self._observations)))  # the oldest
        # the observation is kept with its record, so that its id cannot be reused while the entry lives
        self._observations[id(observation)] = (observation, record)
        return record

    # ------------------------------------------------------------------------------------------------ map
    def map_context(
        self, center_xy: np.ndarray, traffic_light_data: Sequence[TrafficLightStatusData] = ()
    ) -> MapContext:
        """Lanes, crosswalks, drivable area and stop lines around ``center_xy`` (global frame)."""
        point = Point2D(float(center_xy[0]), float(center_xy[1]))
        near = self.proximal_map_objects(point, self.query_radius_m, [*_LANE_LAYERS, SemanticMapLayer.CROSSWALK])
        wide = self.proximal_map_objects(point, self.drivable_radius_m, [SemanticMapLayer.STOP_LINE])
        records = [
            self._lane(obj, layer == SemanticMapLayer.LANE_CONNECTOR)
            for layer in _LANE_LAYERS
            for obj in near.get(layer, ())
        ]
        lights = {str(d.lane_connector_id): int(d.status.value) for d in traffic_light_data}
        lanes = self._lane_set(records, lights)
        crosswalks = PolylineSet.from_arrays(self._rings_of(SemanticMapLayer.CROSSWALK, near))
        drivable = PolylineSet.from_arrays(self.drivable_rings(point, self.drivable_radius_m))
        stop_lines = PolylineSet.from_arrays(self._rings_of(SemanticMapLayer.STOP_LINE, wide))
        return MapContext(lanes=lanes, crosswalks=crosswalks, drivable_area=drivable, stop_lines=stop_lines)

    def _lane(self, obj: object, is_connector: bool) -> _LaneRecord:
        key = str(obj.id)
        record = self._lanes.get(key)
        if record is None:
            record = self._lanes[key] = _LaneRecord(obj, is_connector)
        return record

    def _rings_of(self, layer: SemanticMapLayer, objects: Dict[SemanticMapLayer, list]) -> List[np.ndarray]:
        out = []
        for obj in objects.get(layer, ()):  # a map that lacks the layer has none of it
            key = (int(layer), str(obj.id))
            ring = self._rings.get(key)
            if ring is None:
                ring = self._rings[key] = _ring(obj.polygon)
            out.append(ring)
        return out

    def _lane_set(self, records: List[_LaneRecord], lights: Dict[str, int]) -> LaneSet:
        if not records:
            return LaneSet.empty()
        unknown = int(TrafficLightStatus.UNKNOWN)
        return LaneSet(
            ids=tuple(r.id for r in records),
            centerlines=PolylineSet.from_arrays([r.centerline for r in records]),
            traffic_light=np.array([lights.get(r.id, unknown) for r in records], dtype=np.int64),
            on_route=np.array([r.roadblock_id in self._route for r in records], dtype=bool),
            is_connector=np.array([r.is_connector for r in records], dtype=bool),
            speed_limit_mps=np.array([r.speed_limit_mps for r in records]),
            roadblock_ids=tuple(r.roadblock_id for r in records),
            polygons=PolylineSet.from_arrays([r.polygon for r in records]),
            successor_ids=tuple(r.successors for r in records),
        )
