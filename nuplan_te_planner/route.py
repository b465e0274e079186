"""Route repair: the roadblock route a planner is given, made to start where the ego is and to leave no gaps.

nuPlan hands a planner the route of the logged mission (``PlannerInitialization.route_roadblock_ids``: roadblock and
roadblock connector ids, in driving order). On real logs it is known to be imperfect: it may start at a roadblock
after the one the ego is in, or skip a roadblock connector between two of its roadblocks. Lanes off the route are
then missing from the model's route features and from the scorer's route path (progress). PDM-Closed repairs the
route once, at the first planning step; GameFormer-Planner uses it as given. This module does the repair on an
abstract roadblock graph (written from PDM-Closed's description of it, nothing copied), so that it runs without the
devkit; :mod:`nuplan_te_planner.devkit.route_graph` feeds it nuPlan's map.

1. **Off-route start.** When none of the roadblocks that contain the ego is on the route, search backwards from the
   route's first roadblock (predecessors, at most ``backward_depth`` steps) for one of them and put the path in front
   of the route. When there is no such path, search forwards from the ego's roadblocks (at most ``forward_depth``
   steps) for one of the route's first three roadblocks and replace the part of the route before it with the path.
2. **Gaps.** Where a roadblock does not lead into the next one, search forwards from it for the next one (at most
   ``forward_depth`` steps) and insert the roadblocks in between.

Both searches are breadth first, so each finds a path with the fewest roadblocks. Loops are left as they are: the
planner uses the route as a set (which lanes are on it), so order and repetition do not change what it does.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Callable, Collection, Dict, List, Optional, Sequence, Tuple

#: A roadblock id -> the ids it leads into (successors) or is entered from (predecessors).
Neighbours = Callable[[str], Sequence[str]]


@dataclass(frozen=True)
class RouteRepair:
    """A repaired route and what the repair did.

    :param roadblock_ids: the route after the repair, in driving order.
    :param prepended: roadblocks put in front of the route (the ego started before it).
    :param dropped: roadblocks of the route's start that a forward path from the ego replaced.
    :param inserted: roadblocks filled into gaps.
    :param unresolved: ``(a, b)`` pairs of consecutive roadblocks with no path from ``a`` to ``b`` within the depth,
        and ``("ego", first)`` when the ego's roadblocks could not be joined to the route.
    """

    roadblock_ids: Tuple[str, ...]
    prepended: Tuple[str, ...] = ()
    dropped: Tuple[str, ...] = ()
    inserted: Tuple[str, ...] = ()
    unresolved: Tuple[Tuple[str, str], ...] = ()

    @property
    def changed(self) -> bool:
        return bool(self.prepended or self.dropped or self.inserted)

    def describe(self) -> str:
        """One line for a log."""
        parts = []
        for name, ids in (("prepended", self.prepended), ("dropped", self.dropped), ("inserted", self.inserted)):
            if ids:
                parts.append(f"{name} {', '.join(ids)}")
        for a, b in self.unresolved:
            parts.append(f"no path {a} -> {b}")
        return "; ".join(parts) if parts else "unchanged"


def shortest_path(
    starts: Sequence[str], targets: Collection[str], neighbours: Neighbours, max_depth: int
) -> Optional[List[str]]:
    """Breadth-first search: the path ``[start, ..., target]`` with the fewest steps (at most ``max_depth``) from any
    of ``starts`` to any of ``targets``, or None. A start that is a target is a path of one roadblock."""
    wanted = set(targets)
    parent: Dict[str, Optional[str]] = {}
    frontier = deque()
    for start in starts:
        if start not in parent:
            parent[start] = None
            frontier.append((start, 0))
    while frontier:
        node, depth = frontier.popleft()
        if node in wanted:
            path = [node]
            while parent[path[-1]] is not None:
                path.append(parent[path[-1]])
            return path[::-1]
        if depth == max_depth:
            continue
        for following in neighbours(node):
            if following not in parent:
                parent[following] = node
                frontier.append((following, depth + 1))
    return None


def repair_route(
    route_ids: Sequence[str],
    ego_roadblock_ids: Sequence[str],
    successors: Neighbours,
    predecessors: Neighbours,
    backward_depth: int = 15,
    forward_depth: int = 30,
) -> RouteRepair:
    """Repair ``route_ids`` (driving order) for an ego inside ``ego_roadblock_ids`` (any order; empty: skip step 1).

    :param successors: roadblock id -> the roadblocks it leads into; ``predecessors``: the ones leading into it. Both
        may return ids of roadblocks that are not on the route.
    :raises ValueError: on an empty route (nothing to repair towards: the caller's data is wrong).
    """
    route = [str(r) for r in route_ids]
    if not route:
        raise ValueError("the route has no roadblocks")
    ego = [str(r) for r in ego_roadblock_ids]
    prepended: List[str] = []
    dropped: List[str] = []
    unresolved: List[Tuple[str, str]] = []

    if ego and not set(ego) & set(route):
        backward = shortest_path([route[0]], ego, predecessors, backward_depth)
        if backward is not None:
            prepended = backward[::-1][:-1]  # ego's roadblock ... up to, not including, route[0]
            route = prepended + route
        else:
            forward = shortest_path(ego, route[:3], successors, forward_depth)
            if forward is not None:
                joined = route.index(forward[-1])
                dropped = route[:joined]
                prepended = forward[:-1]
                route = forward + route[joined + 1 :]
            else:
                unresolved.append(("ego", route[0]))

    repaired = [route[0]]
    inserted: List[str] = []
    for current, following in zip(route[:-1], route[1:]):
        if following not in successors(current):
            path = shortest_path([current], [following], successors, forward_depth)
            if path is None:
                unresolved.append((current, following))
            else:
                inserted += path[1:-1]
                repaired += path[1:-1]
        repaired.append(following)
    return RouteRepair(tuple(repaired), tuple(prepended), tuple(dropped), tuple(inserted), tuple(unresolved))
