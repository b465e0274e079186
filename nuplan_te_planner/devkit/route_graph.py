"""nuPlan's map as the roadblock graph :func:`nuplan_te_planner.route.repair_route` searches.

Roadblocks and roadblock connectors are the graph's nodes; ``outgoing_edges`` / ``incoming_edges`` of nuPlan's map
objects its edges (a roadblock leads into connectors, a connector into roadblocks). Lookups are cached per id: the
repair runs once per scenario, at the first planning step, when the ego's position is first known.
"""

from __future__ import annotations

import logging
from typing import Dict, List, Optional, Sequence, Tuple

from nuplan_te_planner.devkit import require_devkit

require_devkit()

from nuplan.common.actor_state.state_representation import Point2D  # noqa: E402
from nuplan.common.maps.abstract_map import AbstractMap  # noqa: E402
from nuplan.common.maps.maps_datatypes import SemanticMapLayer  # noqa: E402

from nuplan_te_planner.route import RouteRepair, repair_route  # noqa: E402

logger = logging.getLogger(__name__)

ROADBLOCK_LAYERS = (SemanticMapLayer.ROADBLOCK, SemanticMapLayer.ROADBLOCK_CONNECTOR)


class RoadblockGraph:
    """Successors and predecessors of roadblocks (and connectors) of one map, by id."""

    def __init__(self, map_api: AbstractMap) -> None:
        self.map_api = map_api
        self._edges: Dict[str, Tuple[Tuple[str, ...], Tuple[str, ...]]] = {}

    def _lookup(self, roadblock_id: str) -> Tuple[Tuple[str, ...], Tuple[str, ...]]:
        edges = self._edges.get(roadblock_id)
        if edges is None:
            block = self._block(roadblock_id)
            if block is None:
                edges = ((), ())
            else:
                edges = (
                    tuple(str(e.id) for e in block.outgoing_edges),
                    tuple(str(e.id) for e in block.incoming_edges),
                )
            self._edges[roadblock_id] = edges
        return edges

    def _block(self, roadblock_id: str) -> Optional[object]:
        for layer in ROADBLOCK_LAYERS:
            block = self.map_api.get_map_object(roadblock_id, layer)
            if block is not None:
                return block
        return None

    def successors(self, roadblock_id: str) -> Sequence[str]:
        return self._lookup(roadblock_id)[0]

    def predecessors(self, roadblock_id: str) -> Sequence[str]:
        return self._lookup(roadblock_id)[1]

    def containing(self, x_m: float, y_m: float, nearest_within_m: float = 5.0) -> List[str]:
        """Ids of the roadblocks and connectors that contain the point (global frame); when none does, the nearest
        one within ``nearest_within_m`` (an ego just beside the road); else none."""
        point = Point2D(float(x_m), float(y_m))
        inside = [str(o.id) for layer in ROADBLOCK_LAYERS for o in self.map_api.get_all_map_objects(point, layer)]
        if inside:
            return inside
        nearest = []
        for layer in ROADBLOCK_LAYERS:
            object_id, distance = self.map_api.get_distance_to_nearest_map_object(point, layer)
            if (
                object_id is not None
                and str(object_id) != "-1"
                and distance is not None
                and distance <= nearest_within_m
            ):
                nearest.append((float(distance), str(object_id)))
        return [min(nearest)[1]] if nearest else []


def repair_nuplan_route(
    map_api: AbstractMap, route_roadblock_ids: Sequence[str], ego_x_m: float, ego_y_m: float
) -> RouteRepair:
    """The route of ``PlannerInitialization`` repaired for an ego at ``(ego_x_m, ego_y_m)`` (global frame); logs
    what changed."""
    graph = RoadblockGraph(map_api)
    repair = repair_route(route_roadblock_ids, graph.containing(ego_x_m, ego_y_m), graph.successors, graph.predecessors)
    if repair.changed or repair.unresolved:
        logger.info("te_gameformer: route repaired: %s", repair.describe())
    return repair
