"""A straight multi-lane road with an optional signalised junction, and scenes on it (tests, benchmarks, demos).

The road runs along +x in the global frame from ``x = start_m`` to ``x = start_m + length_m``. Lanes in the driving
direction are numbered 0 (rightmost, centre at ``y = 0``) upwards (+y, one ``lane_width_m`` apart); optional lanes of
the opposite direction lie beyond them (centre lines running along -x). The road is cut into roadblocks of
``block_length_m``; with ``junction_at_m`` set, a lane-connector roadblock of ``junction_length_m`` (an intersection,
carrying the traffic light) joins the blocks there. Every element is a separate lane with its polygon, speed limit,
successors and roadblock id, so a Scene built here exercises the same code paths as one from nuPlan's map.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional, Sequence, Tuple

import numpy as np

from nuplan_te_planner.scene import (
    AgentsHistory,
    AgentType,
    EgoHistory,
    LaneSet,
    MapContext,
    PolylineSet,
    Scene,
    TrafficLightStatus,
)


@dataclass(frozen=True)
class RoadSpec:
    """Geometry of the road [m, m/s]."""

    lanes: int = 2
    opposite_lanes: int = 0
    lane_width_m: float = 3.5
    start_m: float = -100.0
    length_m: float = 400.0
    block_length_m: float = 50.0
    speed_limit_mps: float = 15.0
    junction_at_m: Optional[float] = None
    junction_length_m: float = 20.0
    junction_light: TrafficLightStatus = TrafficLightStatus.GREEN
    point_spacing_m: float = 1.0


@dataclass(frozen=True)
class AgentSpec:
    """An agent now: box centre, heading, constant speed along its heading over the past, type and size."""

    x_m: float
    y_m: float
    heading_rad: float = 0.0
    speed_mps: float = 0.0
    agent_type: AgentType = AgentType.VEHICLE
    length_m: float = 4.6
    width_m: float = 1.9


def _segments(spec: RoadSpec) -> List[Tuple[float, float, bool]]:
    """(x_from, x_to, is_junction) pieces along the road."""
    pieces: List[Tuple[float, float, bool]] = []
    x = spec.start_m
    end = spec.start_m + spec.length_m
    junction = spec.junction_at_m
    while x < end - 1e-9:
        if junction is not None and x <= junction < min(x + spec.block_length_m, end):
            if junction > x + 1e-9:
                pieces.append((x, junction, False))
            pieces.append((junction, min(junction + spec.junction_length_m, end), True))
            x = min(junction + spec.junction_length_m, end)
            junction = None
            continue
        pieces.append((x, min(x + spec.block_length_m, end), False))
        x = min(x + spec.block_length_m, end)
    return pieces


def build_road(spec: RoadSpec = RoadSpec()) -> Tuple[MapContext, Tuple[str, ...]]:
    """The road's map and its route (the driving-direction roadblocks in order)."""
    ids, lines, polygons, lights, on_route, connector, limits, blocks = [], [], [], [], [], [], [], []
    successors: List[List[str]] = []
    half = spec.lane_width_m / 2.0
    pieces = _segments(spec)
    route = []
    for k, (x0, x1, is_junction) in enumerate(pieces):
        block = f"{'c' if is_junction else 'b'}{k}"
        route.append(block)
        n = max(int(round((x1 - x0) / spec.point_spacing_m)) + 1, 2)
        xs = np.linspace(x0, x1, n)
        for lane in range(spec.lanes):
            y = lane * spec.lane_width_m
            ids.append(f"{block}_l{lane}")
            lines.append(np.stack([xs, np.full(n, y)], 1))
            polygons.append(np.array([[x0, y - half], [x1, y - half], [x1, y + half], [x0, y + half]]))
            lights.append(spec.junction_light if is_junction else TrafficLightStatus.UNKNOWN)
            on_route.append(True)
            connector.append(is_junction)
            limits.append(spec.speed_limit_mps)
            blocks.append(block)
            nxt = pieces[k + 1][2] if k + 1 < len(pieces) else None
            successors.append([f"{'c' if nxt else 'b'}{k + 1}_l{lane}"] if nxt is not None else [])
        for lane in range(spec.opposite_lanes):
            y = (spec.lanes + lane) * spec.lane_width_m
            opposite_block = f"o{k}"
            ids.append(f"{opposite_block}_l{lane}")
            lines.append(np.stack([xs[::-1], np.full(n, y)], 1))
            polygons.append(np.array([[x0, y - half], [x1, y - half], [x1, y + half], [x0, y + half]]))
            lights.append(TrafficLightStatus.UNKNOWN)
            on_route.append(False)
            connector.append(False)
            limits.append(spec.speed_limit_mps)
            blocks.append(opposite_block)
            successors.append([f"o{k - 1}_l{lane}"] if k > 0 else [])
    total_lanes = spec.lanes + spec.opposite_lanes
    x_end = spec.start_m + spec.length_m
    road = np.array(
        [
            [spec.start_m, -half],
            [x_end, -half],
            [x_end, (total_lanes - 1) * spec.lane_width_m + half],
            [spec.start_m, (total_lanes - 1) * spec.lane_width_m + half],
        ]
    )
    lanes = LaneSet(
        ids=tuple(ids),
        centerlines=PolylineSet.from_arrays(lines),
        traffic_light=np.array(lights),
        on_route=np.array(on_route),
        is_connector=np.array(connector),
        speed_limit_mps=np.array(limits),
        roadblock_ids=tuple(blocks),
        polygons=PolylineSet.from_arrays(polygons),
        successor_ids=tuple(tuple(s) for s in successors),
    )
    crosswalks = PolylineSet.empty()
    if spec.junction_at_m is not None:
        x = spec.junction_at_m + spec.junction_length_m - 4.0
        crosswalks = PolylineSet.from_arrays(
            [np.array([[x, -half], [x + 3.0, -half], [x + 3.0, road[2, 1]], [x, road[2, 1]]])]
        )
    return MapContext(lanes=lanes, crosswalks=crosswalks, drivable_area=PolylineSet.from_arrays([road])), tuple(route)


def make_scene(
    ego_xy: Sequence[float] = (0.0, 0.0),
    ego_heading_rad: float = 0.0,
    ego_speed_mps: float = 10.0,
    agents: Sequence[AgentSpec] = (),
    road: RoadSpec = RoadSpec(),
    history_steps: int = 21,
    dt_s: float = 0.1,
    time_s: float = 10.0,
) -> Scene:
    """A scene at ``time_s`` with constant-velocity pasts (ego pose at the rear axle)."""
    map_context, route = build_road(road)
    back = (np.arange(history_steps) - (history_steps - 1)) * dt_s  # (T,) <= 0
    direction = np.array([np.cos(ego_heading_rad), np.sin(ego_heading_rad)])
    ego_xy_hist = np.asarray(ego_xy, dtype=np.float64)[None] + back[:, None] * ego_speed_mps * direction[None]
    ego = EgoHistory(
        time_s=time_s + back,
        pose=np.concatenate([ego_xy_hist, np.full((history_steps, 1), ego_heading_rad)], 1),
        velocity_body=np.tile([ego_speed_mps, 0.0], (history_steps, 1)),
        acceleration_body=np.zeros((history_steps, 2)),
    )
    if agents:
        heading = np.array([a.heading_rad for a in agents])
        speed = np.array([a.speed_mps for a in agents])
        now = np.array([[a.x_m, a.y_m] for a in agents])
        vel = speed[:, None] * np.stack([np.cos(heading), np.sin(heading)], 1)  # (A, 2)
        xy = now[None] + back[:, None, None] * vel[None]
        pose = np.concatenate([xy, np.broadcast_to(heading[None, :, None], xy.shape[:2] + (1,))], -1)
        agents_history = AgentsHistory(
            track_tokens=tuple(f"agent_{i}" for i in range(len(agents))),
            agent_type=np.array([int(a.agent_type) for a in agents]),
            observed=np.ones((history_steps, len(agents)), dtype=bool),
            pose=pose,
            velocity=np.broadcast_to(vel[None], (history_steps, len(agents), 2)).copy(),
            size=np.broadcast_to(
                np.array([[a.length_m, a.width_m] for a in agents])[None], (history_steps, len(agents), 2)
            ).copy(),
        )
    else:
        agents_history = AgentsHistory.empty(history_steps)
    return Scene(ego=ego, agents=agents_history, map=map_context, route_roadblock_ids=route)


def traffic_scene(num_agents: int, seed: int = 0, road: RoadSpec = RoadSpec(lanes=3, opposite_lanes=1)) -> Scene:
    """The ego at 10 m/s among ``num_agents`` vehicles, pedestrians and cyclists scattered within 60 m (benchmarks)."""
    rng = np.random.default_rng(seed)
    specs = []
    lanes_total = road.lanes + road.opposite_lanes
    while len(specs) < num_agents:
        x = float(rng.uniform(-50.0, 60.0))
        lane = int(rng.integers(0, lanes_total))
        y = lane * road.lane_width_m + float(rng.normal(0.0, 0.2))
        if abs(x) < 8.0 and lane == 0:
            continue
        if any(abs(s.x_m - x) < 7.0 and abs(s.y_m - y) < 2.5 for s in specs):
            continue
        opposite = lane >= road.lanes
        kind = AgentType(int(rng.choice([0, 0, 0, 0, 1, 2])))
        length, width = {
            AgentType.VEHICLE: (4.6, 1.9),
            AgentType.PEDESTRIAN: (0.6, 0.6),
            AgentType.BICYCLE: (1.8, 0.6),
        }[kind]
        specs.append(AgentSpec(x, y, np.pi if opposite else 0.0, float(rng.uniform(2.0, 12.0)), kind, length, width))
    return make_scene(agents=specs, road=road)
