"""Route repair on small roadblock graphs: an off-route start, gaps, what cannot be repaired."""

from __future__ import annotations

from typing import Dict, List

import pytest

from nuplan_te_planner.route import repair_route, shortest_path

# a -> b -> c -> d -> e -> f, with a side road x -> y -> c and a loop-free branch b -> z
EDGES = [("a", "b"), ("b", "c"), ("c", "d"), ("d", "e"), ("e", "f"), ("x", "y"), ("y", "c"), ("b", "z")]


def graph(edges=EDGES):
    successors: Dict[str, List[str]] = {}
    predecessors: Dict[str, List[str]] = {}
    for u, v in edges:
        successors.setdefault(u, []).append(v)
        predecessors.setdefault(v, []).append(u)
    return (lambda r: successors.get(r, [])), (lambda r: predecessors.get(r, []))


def repair(route, ego, **kwargs):
    successors, predecessors = graph(kwargs.pop("edges", EDGES))
    return repair_route(route, ego, successors, predecessors, **kwargs)


def test_a_sound_route_is_left_as_it_is():
    result = repair(["b", "c", "d"], ["b"])
    assert result.roadblock_ids == ("b", "c", "d") and not result.changed and result.describe() == "unchanged"


def test_an_ego_before_the_route_gets_the_roadblocks_up_to_it():
    result = repair(["c", "d", "e"], ["a"])
    assert result.roadblock_ids == ("a", "b", "c", "d", "e")
    assert result.prepended == ("a", "b") and result.changed


def test_an_ego_that_can_only_reach_the_route_forwards_replaces_its_start():
    # the route starts at d, the ego is in x: no predecessor path from d back to x within depth 1, a forward one
    result = repair(["d", "e", "f"], ["x"], backward_depth=1)
    assert result.roadblock_ids == ("x", "y", "c", "d", "e", "f")
    result = repair(["b", "c", "d"], ["x"])  # x never leads back to b: forwards to c, b is dropped
    assert result.roadblock_ids == ("x", "y", "c", "d")
    assert result.prepended == ("x", "y") and result.dropped == ("b",)


def test_gaps_are_filled_with_the_shortest_path():
    result = repair(["a", "d", "f"], ["a"])
    assert result.roadblock_ids == ("a", "b", "c", "d", "e", "f")
    assert result.inserted == ("b", "c", "e")


def test_what_cannot_be_repaired_is_reported_and_kept():
    result = repair(["a", "f"], ["a"], forward_depth=3)  # a -> f takes 5 steps
    assert result.roadblock_ids == ("a", "f") and result.unresolved == (("a", "f"),) and not result.changed
    result = repair(["d", "e"], ["z"])  # z leads nowhere and nothing leads from d back to z
    assert result.roadblock_ids == ("d", "e") and result.unresolved == (("ego", "d"),)
    assert "no path ego -> d" in result.describe()


def test_an_ego_in_several_roadblocks_counts_as_on_the_route_when_one_is():
    assert not repair(["c", "d"], ["y", "c"]).changed


def test_no_ego_roadblock_skips_the_start_repair_and_an_empty_route_is_an_error():
    assert repair(["c", "d"], []).roadblock_ids == ("c", "d")
    with pytest.raises(ValueError, match="no roadblocks"):
        repair([], ["a"])


def test_shortest_path_respects_the_depth_and_prefers_fewer_steps():
    successors, _ = graph(EDGES + [("a", "c")])
    assert shortest_path(["a"], ["d"], successors, 10) == ["a", "c", "d"]
    assert shortest_path(["a"], ["d"], successors, 1) is None
    assert shortest_path(["a"], ["a"], successors, 0) == ["a"]
