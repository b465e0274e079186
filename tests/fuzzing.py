"""Mutated Synth14 scenes for the property-based fuzz suite (tests/test_fuzz.py, ``make fuzz``).

A case is a Synth14 scene (any family, several steps) with one to three mutations, drawn with hypothesis (so a
failure shrinks to the smallest scene and mutation list that shows it). Each mutation says what the planner owes
for it: ``OK`` (plan it, no repair needed), ``REPAIR`` (plan it and say what was repaired) or ``CALLER_ERROR`` (the
documented ``ValueError`` of a non-finite current ego state) or ``REFUSED`` (a scene that its own constructor refuses
with a ``ValueError``, asserted; the case goes on without that mutation).

:data:`STATS` counts the cases per mutation and keeps the step times; the suite's conftest prints them.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections import Counter
from typing import Callable, Dict, List, Optional, Tuple

import numpy as np
from hypothesis import strategies as st

from nuplan_te_planner.scenarios.families import generate
from nuplan_te_planner.scene import (
    AgentsHistory,
    AgentType,
    EgoHistory,
    LaneSet,
    PolylineSet,
    Scene,
    TrafficLightStatus,
)

OK, REPAIR, CALLER_ERROR, REFUSED = "ok", "repair", "caller_error", "refused"
#: A UTM-scale offset of every coordinate (nuPlan's maps are in UTM: x ~ 664,000 m, y ~ 3,997,000 m).
UTM_OFFSET_M = np.array([664_000.0, 3_997_000.0])
MAP_LAYERS = ("lane_centerlines", "lane_polygons", "crosswalks", "drivable_area", "stop_lines")


@dataclasses.dataclass
class FuzzStats:
    """What the fuzz cases exercised: cases per mutation and outcome, step times [ms]."""

    mutations: Counter = dataclasses.field(default_factory=Counter)
    outcomes: Counter = dataclasses.field(default_factory=Counter)
    step_ms: List[float] = dataclasses.field(default_factory=list)
    utm_deviation_m: float = 0.0  # the largest trajectory change [m] under the UTM offset

    def summary(self) -> List[str]:
        if not self.mutations:
            return []
        cases = sum(self.outcomes.values())
        lines = [f"fuzz: {cases} cases; outcomes " + ", ".join(f"{k} {v}" for k, v in sorted(self.outcomes.items()))]
        lines += [f"  {name:<32} {count:>6}" for name, count in sorted(self.mutations.items())]
        if self.step_ms:
            p50, p99 = np.percentile(self.step_ms, [50, 99])
            lines.append(f"fuzz: plan() step time over {len(self.step_ms)} steps: p50 {p50:.1f} ms, p99 {p99:.1f} ms")
        lines.append(f"fuzz: largest trajectory change under the UTM offset {1000 * self.utm_deviation_m:.4f} mm")
        return lines


STATS = FuzzStats()


@functools.cache
def _scenario(family: str, seed: int):
    return generate(family, seed)


def base_scene(family: str, seed: int, step_offset: int) -> Scene:
    scenario = _scenario(family, seed)
    return scenario.scene(scenario.start_step + step_offset)


# ------------------------------------------------------------------------------------------------ map helpers
def _layer(scene: Scene, layer: str) -> PolylineSet:
    lanes = scene.map.lanes
    if layer == "lane_centerlines":
        return lanes.centerlines
    if layer == "lane_polygons":
        return lanes.polygons if lanes.polygons is not None else PolylineSet.empty()
    return getattr(scene.map, layer)


def _with_layer(scene: Scene, layer: str, polylines: PolylineSet) -> Scene:
    lanes = scene.map.lanes
    if layer == "lane_centerlines":
        map_context = dataclasses.replace(scene.map, lanes=dataclasses.replace(lanes, centerlines=polylines))
    elif layer == "lane_polygons":
        map_context = dataclasses.replace(scene.map, lanes=dataclasses.replace(lanes, polygons=polylines))
    else:
        map_context = dataclasses.replace(scene.map, **{layer: polylines})
    return dataclasses.replace(scene, map=map_context)


def _replace_element(polylines: PolylineSet, index: int, points: np.ndarray) -> PolylineSet:
    elements = [polylines.element(i) for i in range(len(polylines))]
    elements[index] = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    return PolylineSet.from_arrays(elements)


def _bad_value(data) -> float:
    return data.draw(st.sampled_from([math.nan, math.inf, -math.inf, 1e12, -1e12]), label="bad value")


def _element_geometry(kind: str) -> Callable:
    def mutate(scene: Scene, data) -> Tuple[Scene, str]:
        layer = data.draw(st.sampled_from(MAP_LAYERS), label="layer")
        polylines = _layer(scene, layer)
        if len(polylines) == 0:
            return scene, OK
        i = data.draw(st.integers(0, len(polylines) - 1), label="element")
        points = polylines.element(i).copy()
        expect = REPAIR
        if kind == "bad_point":
            j = data.draw(st.integers(0, len(points) - 1), label="point")
            points[j, data.draw(st.integers(0, 1), label="axis")] = _bad_value(data)
        elif kind == "one_point":
            points = points[:1]
        elif kind == "repeated_point":  # every point the same: no length, no area
            points = np.repeat(points[:1], data.draw(st.integers(2, 5), label="repeats"), axis=0)
        elif kind == "doubled_points":  # every point twice: the same geometry
            points, expect = np.repeat(points, 2, axis=0), OK
        elif kind == "collinear":  # a ring (or line) folded onto one straight line: no area
            direction = np.array([1.0, 0.5])
            points = points[:1] + np.linspace(0.0, 10.0, max(len(points), 3))[:, None] * direction
            expect = REPAIR if layer in ("lane_polygons", "drivable_area") else OK  # the scorer's polygons
        elif kind == "self_intersecting":  # a bow tie: two corners swapped
            if len(points) < 4:
                return scene, OK
            points[[1, 2]] = points[[2, 1]]
            expect = OK
        return _with_layer(scene, layer, _replace_element(polylines, i, points)), expect

    mutate.__name__ = f"map_{kind}"
    return mutate


def map_layer_empty(scene: Scene, data) -> Tuple[Scene, str]:
    layer = data.draw(st.sampled_from(("lanes", "crosswalks", "drivable_area", "stop_lines")), label="layer")
    if layer == "lanes":
        return dataclasses.replace(scene, map=dataclasses.replace(scene.map, lanes=LaneSet.empty())), OK
    return dataclasses.replace(scene, map=dataclasses.replace(scene.map, **{layer: PolylineSet.empty()})), OK


def lights(scene: Scene, data) -> Tuple[Scene, str]:
    lanes = scene.map.lanes
    if len(lanes) == 0:
        return scene, OK
    values = data.draw(st.lists(st.sampled_from(list(TrafficLightStatus)), min_size=len(lanes), max_size=len(lanes)))
    return dataclasses.replace(
        scene, map=dataclasses.replace(scene.map, lanes=dataclasses.replace(lanes, traffic_light=np.array(values)))
    ), OK


# ------------------------------------------------------------------------------------------------ route
def route_missing(scene: Scene, data) -> Tuple[Scene, str]:
    return dataclasses.replace(scene, route_roadblock_ids=()), OK


def route_unknown_ids(scene: Scene, data) -> Tuple[Scene, str]:
    keep = data.draw(st.booleans(), label="keep the known ids")
    unknown = ("no_such_roadblock_a", "no_such_roadblock_b")
    return dataclasses.replace(scene, route_roadblock_ids=(scene.route_roadblock_ids if keep else ()) + unknown), OK


def route_one_point_lane(scene: Scene, data) -> Tuple[Scene, str]:
    lanes = scene.map.lanes
    on_route = np.flatnonzero(lanes.on_route)
    if len(on_route) == 0:
        return scene, OK
    i = int(on_route[data.draw(st.integers(0, len(on_route) - 1), label="route lane")])
    centerlines = _replace_element(lanes.centerlines, i, lanes.centerlines.element(i)[:1])
    return _with_layer(scene, "lane_centerlines", centerlines), REPAIR


# ------------------------------------------------------------------------------------------------ agents
def _replace_agents(scene: Scene, **fields) -> Scene:
    return dataclasses.replace(scene, agents=dataclasses.replace(scene.agents, **fields))  # validated again


def _pick_agent(scene: Scene, data) -> Optional[int]:
    """One of the scene's agents (None where it has none)."""
    if len(scene.agents) == 0:
        return None
    return data.draw(st.integers(0, len(scene.agents) - 1), label="agent")


def agents_none(scene: Scene, data) -> Tuple[Scene, str]:
    return dataclasses.replace(scene, agents=AgentsHistory.empty(scene.agents.steps)), OK


def agent_non_finite(scene: Scene, data) -> Tuple[Scene, str]:
    a, i = scene.agents, _pick_agent(scene, data)
    if i is None:
        return scene, OK
    field = data.draw(st.sampled_from(("pose", "velocity", "size")), label="field")
    now = data.draw(st.booleans(), label="current step")
    values = getattr(a, field).copy()
    t = -1 if now or a.steps == 1 else data.draw(st.integers(0, a.steps - 2), label="past step")
    values[t, i, data.draw(st.integers(0, values.shape[-1] - 1), label="component")] = data.draw(
        st.sampled_from([math.nan, math.inf, -math.inf]), label="value"
    )
    needs_word = bool(a.observed[t, i])  # an unobserved sample is ignored anyway
    return _replace_agents(scene, **{field: values}), REPAIR if needs_word else OK


def agent_huge(scene: Scene, data) -> Tuple[Scene, str]:
    a, i = scene.agents, _pick_agent(scene, data)
    if i is None:
        return scene, OK
    field = data.draw(st.sampled_from(("position", "velocity", "size")), label="field")
    value = data.draw(st.sampled_from([1e6, -1e6, 1e12]), label="value")
    pose, velocity, size = a.pose.copy(), a.velocity.copy(), a.size.copy()
    {"position": pose[..., :2], "velocity": velocity, "size": size}[field][:, i] = value
    return _replace_agents(scene, pose=pose, velocity=velocity, size=size), OK


def agent_box_size(scene: Scene, data) -> Tuple[Scene, str]:
    a, i = scene.agents, _pick_agent(scene, data)
    if i is None:
        return scene, OK
    size = a.size.copy()
    size[:, i] = data.draw(st.sampled_from([(0.0, 0.0), (-4.5, 1.8), (4.5, -1.8), (0.0, 1.8)]), label="size")
    negative = (size[:, i] < 0).any() and a.observed[:, i].any()
    return _replace_agents(scene, size=size), REPAIR if negative else OK


def agent_duplicates(scene: Scene, data) -> Tuple[Scene, str]:
    """A track token repeated (an adapter may hand that over: the constructor's check is bypassed)."""
    a, i = scene.agents, _pick_agent(scene, data)
    if i is None:
        return scene, OK
    tokens = a.track_tokens + (a.track_tokens[i],)
    take = np.concatenate([np.arange(len(a)), [i]])
    pose = a.pose[:, take].copy()
    pose[:, -1, :2] += (1.0, 0.5)  # the copy stands beside the original
    duplicated = object.__new__(AgentsHistory)
    for name, value in (
        ("track_tokens", tokens),
        ("agent_type", a.agent_type[take]),
        ("observed", a.observed[:, take]),
        ("pose", pose),
        ("velocity", a.velocity[:, take]),
        ("size", a.size[:, take]),
    ):
        object.__setattr__(duplicated, name, value)
    return dataclasses.replace(scene, agents=duplicated), REPAIR


def agents_hundreds(scene: Scene, data) -> Tuple[Scene, str]:
    count = data.draw(st.integers(100, 300), label="agents")
    rng = np.random.default_rng(data.draw(st.integers(0, 2**16), label="agent seed"))
    t = scene.agents.steps
    centre = scene.ego.current_pose[:2]
    xy = centre + rng.uniform(-80.0, 80.0, (count, 2))
    velocity = rng.normal(0.0, 5.0, (count, 2))
    back = (np.arange(t) - (t - 1)) * 0.1
    pose = np.concatenate(
        [
            xy[None] + back[:, None, None] * velocity[None],
            np.broadcast_to(rng.uniform(-3, 3, count), (t, count))[..., None],
        ],
        -1,
    )
    agents = AgentsHistory(
        tuple(f"crowd_{k}" for k in range(count)),
        rng.choice([int(x) for x in AgentType], count),
        np.ones((t, count), bool),
        pose,
        np.broadcast_to(velocity, (t, count, 2)).copy(),
        np.broadcast_to(rng.uniform(0.5, 12.0, (count, 2)), (t, count, 2)).copy(),
    )
    return dataclasses.replace(scene, agents=agents), OK


def agent_on_ego(scene: Scene, data) -> Tuple[Scene, str]:
    """A vehicle whose box covers the ego now (tracked boxes are noisy), driving with it."""
    ego = scene.ego
    heading = ego.pose[:, 2]
    speed = ego.velocity_body[:, 0]
    offset = data.draw(st.floats(-1.0, 1.0), label="offset along the ego [m]")
    along = np.stack([np.cos(heading), np.sin(heading)], -1)
    pose = np.concatenate([ego.pose[:, :2] + (1.4 + offset) * along, heading[:, None]], -1)[:, None]
    a = scene.agents
    agents = AgentsHistory(
        a.track_tokens + ("on_the_ego",),
        np.concatenate([a.agent_type, [int(AgentType.VEHICLE)]]),
        np.concatenate([a.observed, np.ones((a.steps, 1), bool)], 1),
        np.concatenate([a.pose, pose], 1),
        np.concatenate([a.velocity, (speed[:, None] * along)[:, None]], 1),
        np.concatenate([a.size, np.broadcast_to([4.6, 1.9], (a.steps, 1, 2))], 1),
    )
    return dataclasses.replace(scene, agents=agents), OK


# ------------------------------------------------------------------------------------------------ ego
def _replace_ego(scene: Scene, **fields) -> Scene:
    return dataclasses.replace(scene, ego=dataclasses.replace(scene.ego, **fields))  # validated again


def ego_speed(scene: Scene, data) -> Tuple[Scene, str]:
    speed = data.draw(st.sampled_from([0.0, 40.0, -3.0]), label="speed [m/s]")
    velocity = scene.ego.velocity_body.copy()
    velocity[:, 0], velocity[:, 1] = speed, 0.0
    return _replace_ego(scene, velocity_body=velocity), OK


def ego_off_the_map(scene: Scene, data) -> Tuple[Scene, str]:
    distance = data.draw(st.sampled_from([30.0, 200.0, 5000.0]), label="distance [m]")
    shift = np.array([distance, -distance]) / np.sqrt(2.0)
    pose = scene.ego.pose.copy()
    pose[:, :2] += shift
    return _replace_ego(scene, pose=pose), OK


def ego_short_history(scene: Scene, data) -> Tuple[Scene, str]:
    keep = data.draw(st.integers(1, 4), label="steps kept")
    e, a = scene.ego, scene.agents
    ego = EgoHistory(
        e.time_s[-keep:],
        e.pose[-keep:],
        e.velocity_body[-keep:],
        e.acceleration_body[-keep:],
        None if e.steering_angle is None else e.steering_angle[-keep:],
    )
    agents = AgentsHistory(
        a.track_tokens, a.agent_type, a.observed[-keep:], a.pose[-keep:], a.velocity[-keep:], a.size[-keep:]
    )
    return dataclasses.replace(scene, ego=ego, agents=agents), OK


def ego_repeated_timestamps(scene: Scene, data) -> Tuple[Scene, str]:
    if len(scene.ego.time_s) < 2:
        return scene, OK
    time_s = scene.ego.time_s.copy()
    time_s[-2] = time_s[-1]
    return scene, _refused(lambda: _replace_ego(scene, time_s=time_s))


def ego_non_finite(scene: Scene, data) -> Tuple[Scene, str]:
    field = data.draw(st.sampled_from(("pose", "velocity_body", "acceleration_body", "steering_angle")), label="field")
    now = data.draw(st.booleans(), label="current step")
    e = scene.ego
    values = getattr(e, field)
    if values is None:
        return scene, OK
    values = values.copy()
    steps = len(e.time_s)
    t = steps - 1 if now or steps == 1 else data.draw(st.integers(0, steps - 2), label="past step")
    bad = data.draw(st.sampled_from([math.nan, math.inf]), label="value")
    if values.ndim == 1:
        values[t] = bad
    else:
        values[t, data.draw(st.integers(0, values.shape[1] - 1), label="component")] = bad
    caller_error = t == steps - 1 and field in ("pose", "velocity_body")  # README: the planner cannot start there
    return _replace_ego(scene, **{field: values}), CALLER_ERROR if caller_error else REPAIR


def _refused(build: Callable[[], Scene]) -> str:
    try:
        build()
    except ValueError:
        return REFUSED
    raise AssertionError("the scene's constructor accepted what it documents as a caller's mistake")


#: Every mutation, in the order a case applies those it draws, so that none undoes an earlier one's damage (which the
#: case then expects a word about): whole-set replacements first, then harmless reshapes, then damage; duplicate
#: tokens last (nothing may rebuild the agents after it: the constructor refuses duplicates).
MUTATIONS: Dict[str, Callable] = {
    m.__name__: m
    for m in [
        agents_none,
        agents_hundreds,
        map_layer_empty,
        route_missing,
        ego_short_history,
        ego_off_the_map,
        ego_speed,
        *(
            _element_geometry(k)
            for k in ("doubled_points", "self_intersecting", "collinear", "bad_point", "one_point", "repeated_point")
        ),
        lights,
        route_unknown_ids,
        route_one_point_lane,
        agent_huge,
        agent_box_size,
        agent_on_ego,
        agent_non_finite,
        ego_repeated_timestamps,
        ego_non_finite,
        agent_duplicates,
    ]
}


def translated(scene: Scene, offset_xy: np.ndarray) -> Scene:
    """Every global coordinate moved by ``offset_xy`` [m] (velocities and headings unchanged)."""

    def move(polylines: PolylineSet) -> PolylineSet:
        return PolylineSet(polylines.points_xy + offset_xy, polylines.starts)

    ego, agents, lanes = scene.ego, scene.agents, scene.map.lanes
    ego_pose, agent_pose = ego.pose.copy(), agents.pose.copy()
    ego_pose[:, :2] += offset_xy
    agent_pose[..., :2] += offset_xy
    moved_agents = object.__new__(AgentsHistory)  # keeps duplicate tokens, as the scene had them
    for name in ("track_tokens", "agent_type", "observed", "velocity", "size"):
        object.__setattr__(moved_agents, name, getattr(agents, name))
    object.__setattr__(moved_agents, "pose", agent_pose)
    lanes = dataclasses.replace(
        lanes,
        centerlines=move(lanes.centerlines),
        polygons=None if lanes.polygons is None else move(lanes.polygons),
    )
    map_context = dataclasses.replace(
        scene.map,
        lanes=lanes,
        crosswalks=move(scene.map.crosswalks),
        drivable_area=move(scene.map.drivable_area),
        stop_lines=move(scene.map.stop_lines),
    )
    return dataclasses.replace(scene, ego=dataclasses.replace(ego, pose=ego_pose), agents=moved_agents, map=map_context)
