"""A dense city grid: the benchmark scene with as much map and traffic around the ego as recorded urban driving.

Recorded urban frames hold about 60 lanes and lane connectors within 60 m of the ego and about 45 agents within 80 m;
Synth14 frames hold 3-24 lanes and 2-12 agents. :func:`city_grid_scene` builds a grid of four-way junctions
(:func:`~nuplan_te_planner.scenarios.layouts.junction`, one lane each way, straight / left / right connectors,
crosswalks, traffic lights) whose arms join their neighbours', and puts the ego on the road into the centre junction
with a route straight through it and through the next junction north. The agents (vehicles, cyclists, pedestrians on
the crosswalks, parked objects) stand on the map with constant-velocity pasts. Metres, seconds, global frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Tuple

import numpy as np

from nuplan_te_planner.scenarios import geometry, layouts
from nuplan_te_planner.scenarios.map import MapBuilder, ScenarioMap
from nuplan_te_planner.scene import AgentsHistory, AgentType, EgoHistory, Scene, TrafficLightStatus

HISTORY_STEPS = 21
#: No agent starts closer to the ego's rear axle [m] (the scene does not begin with a collision).
EGO_CLEARANCE_M = 10.0
DT_S = 0.1
#: Box (length, width) [m] per kind of agent.
AGENT_SIZE_M = {
    AgentType.VEHICLE: (4.6, 1.9),
    AgentType.BICYCLE: (1.8, 0.6),
    AgentType.PEDESTRIAN: (0.6, 0.6),
    AgentType.STATIC_OBJECT: (0.5, 0.5),
}


#: Per arm: the step to the neighbouring junction (column, row) and the neighbour's arm that faces back.
NEIGHBOURS = (("E", (1, 0), "W"), ("N", (0, 1), "S"), ("W", (-1, 0), "E"), ("S", (0, -1), "N"))


@dataclass(frozen=True)
class CityGrid:
    """The grid's map, its junctions (``junctions[(column, row)]``), the ego's lane path and route."""

    map: ScenarioMap
    junctions: Dict[Tuple[int, int], layouts.Junction]
    ego_lane_ids: Tuple[str, ...]
    route_roadblock_ids: Tuple[str, ...]
    light_states: Dict[str, int]


def city_grid(size: int = 3, arm_length_m: float = 20.0, speed_limit_mps: float = 11.0) -> CityGrid:
    """``size x size`` junctions, centres ``2 (half size + arm)`` apart, each arm joined to the neighbour's.

    Lights: in the centre column the north-south connectors are green and the east-west ones red; elsewhere the other
    way round. The ego's path enters the centre junction from the south and crosses the two junctions north of it.
    """
    if size < 3 or size % 2 == 0:
        raise ValueError("the grid needs an odd size of at least 3 (the ego crosses the centre and the next junction)")
    builder = MapBuilder(speed_limit_mps=speed_limit_mps)
    half = builder.lane_width_m + 8.0  # layouts.junction's half size
    pitch = 2.0 * (half + arm_length_m)
    junctions: Dict[Tuple[int, int], layouts.Junction] = {}
    for col in range(size):
        for row in range(size):
            junctions[(col, row)] = layouts.junction(
                builder,
                arm_length_m=arm_length_m,
                center=(col * pitch, row * pitch),
                lights=True,
                speed_limit_mps=speed_limit_mps,
                prefix=f"j{col}{row}_",
            )
    for (col, row), j in junctions.items():  # the outgoing arm continues as the neighbour's incoming arm
        for arm, (dc, dr), opposite in (
            ("E", (1, 0), "W"),
            ("N", (0, 1), "S"),
            ("W", (-1, 0), "E"),
            ("S", (0, -1), "N"),
        ):
            neighbour = junctions.get((col + dc, row + dr))
            if neighbour is not None:
                builder.connect(j.outgoing[arm].lanes[-1][0], neighbour.incoming[opposite].lanes[0][0])
    scenario_map = builder.build()
    mid = size // 2
    south, centre, north = junctions[(mid, mid - 1)], junctions[(mid, mid)], junctions[(mid, mid + 1)]
    lane_ids = tuple(
        south.outgoing["N"].lane_path(0) + centre.lane_path("S", "straight") + north.lane_path("S", "straight")
    )
    route = tuple(south.outgoing["N"].roadblocks) + centre.route("S", "straight") + north.route("S", "straight")
    lights: Dict[str, int] = {}
    for (col, _), j in junctions.items():
        for (arm, _), lane_id in j.connectors.items():
            north_south = arm in ("N", "S")
            green = north_south if col == mid else not north_south
            lights[lane_id] = int(TrafficLightStatus.GREEN if green else TrafficLightStatus.RED)
    return CityGrid(scenario_map, junctions, lane_ids, route, lights)


def _pose_on(line: np.ndarray, s_m: float) -> np.ndarray:
    """``(3,)`` x, y, heading at arc length ``s_m`` of a polyline."""
    arc = geometry.arc_length(line)
    s = float(np.clip(s_m, 0.0, arc[-1]))
    heading = geometry.headings(line)
    k = int(np.clip(np.searchsorted(arc, s, side="right") - 1, 0, len(line) - 2))
    frac = (s - arc[k]) / max(arc[k + 1] - arc[k], 1e-9)
    xy = line[k] + frac * (line[k + 1] - line[k])
    return np.array([xy[0], xy[1], heading[k]])


def city_grid_scene(num_agents: int = 45, seed: int = 0, ego_speed_mps: float = 8.0, radius_m: float = 60.0) -> Scene:
    """The ego 10 m before the centre junction at ``ego_speed_mps`` among ``num_agents`` agents within 80 m: about
    two thirds vehicles on lanes and connectors, the rest cyclists, pedestrians on crosswalks and parked objects.
    The map is cut at ``radius_m`` around the ego as :meth:`ScenarioMap.context` cuts Synth14's."""
    grid = city_grid()
    scenario_map = grid.map
    rng = np.random.default_rng(seed)
    ego_path = scenario_map.path(grid.ego_lane_ids)
    entry = scenario_map.centerline(grid.ego_lane_ids[2])[0]  # the centre junction's connector starts here
    entry_s = float(geometry.arc_length(ego_path)[np.argmin(np.linalg.norm(ego_path - entry, axis=1))])
    ego_now = _pose_on(ego_path, entry_s - 10.0)
    back = (np.arange(HISTORY_STEPS) - (HISTORY_STEPS - 1)) * DT_S
    ego_xy = ego_now[None, :2] + back[:, None] * ego_speed_mps * np.array([np.cos(ego_now[2]), np.sin(ego_now[2])])
    ego = EgoHistory(
        time_s=10.0 + back,
        pose=np.concatenate([ego_xy, np.full((HISTORY_STEPS, 1), ego_now[2])], 1),
        velocity_body=np.tile([ego_speed_mps, 0.0], (HISTORY_STEPS, 1)),
        acceleration_body=np.zeros((HISTORY_STEPS, 2)),
    )

    lanes = scenario_map.lanes
    near = np.flatnonzero(lanes.centerlines.min_distance_to(ego_now[:2]) <= 75.0)
    kinds = [AgentType.PEDESTRIAN] * (num_agents // 6) + [AgentType.STATIC_OBJECT] * (num_agents // 15)
    kinds += [AgentType.BICYCLE] * (num_agents // 10)
    kinds = [AgentType.VEHICLE] * (num_agents - len(kinds)) + kinds
    walks = scenario_map.crosswalks
    placed: List[np.ndarray] = [ego_now[:2]]
    poses, speeds, types = [], [], []
    for kind in kinds:
        for _ in range(200):  # draw until the agent stands clear of everyone placed (the grid has room for all)
            if kind == AgentType.PEDESTRIAN:
                ring = walks.element(int(rng.integers(len(walks))))
                a, b = (ring[0] + ring[1]) / 2, (ring[2] + ring[3]) / 2
                xy = a + rng.uniform(0.0, 1.0) * (b - a)
                heading = float(np.arctan2(*(b - a)[::-1]) + (np.pi if rng.random() < 0.5 else 0.0))
                pose, speed, clearance = np.array([xy[0], xy[1], heading]), float(rng.uniform(0.8, 1.5)), 1.5
            else:
                line = lanes.centerlines.element(int(rng.choice(near)))
                pose = _pose_on(line, rng.uniform(0.0, geometry.arc_length(line)[-1]))
                if kind == AgentType.STATIC_OBJECT:  # on the lane's edge
                    pose[:2] += 1.3 * np.array([np.sin(pose[2]), -np.cos(pose[2])])
                speed = {AgentType.VEHICLE: rng.uniform(0.0, 10.0), AgentType.BICYCLE: rng.uniform(2.0, 5.0)}.get(
                    kind, 0.0
                )
                clearance = 7.0 if kind == AgentType.VEHICLE else 3.0
            to_ego = float(np.linalg.norm(pose[:2] - ego_now[:2]))
            to_others = np.linalg.norm(np.asarray(placed[1:]) - pose[:2], axis=1) if len(placed) > 1 else np.inf
            if EGO_CLEARANCE_M < to_ego <= 80.0 and np.min(to_others) > clearance:
                break
        placed.append(pose[:2])
        poses.append(pose)
        speeds.append(float(speed))
        types.append(int(kind))
    pose_now = np.array(poses).reshape(-1, 3)
    speed = np.array(speeds)
    velocity = speed[:, None] * np.stack([np.cos(pose_now[:, 2]), np.sin(pose_now[:, 2])], 1)  # (A, 2)
    xy = pose_now[None, :, :2] + back[:, None, None] * velocity[None]
    history_pose = np.concatenate([xy, np.broadcast_to(pose_now[None, :, 2:], xy.shape[:2] + (1,))], -1)
    size = np.array([AGENT_SIZE_M[AgentType(t)] for t in types]).reshape(-1, 2)
    agents = AgentsHistory(
        track_tokens=tuple(f"agent_{i}" for i in range(len(types))),
        agent_type=np.array(types, dtype=np.int64),
        observed=np.ones((HISTORY_STEPS, len(types)), dtype=bool),
        pose=history_pose,
        velocity=np.broadcast_to(velocity[None], (HISTORY_STEPS, len(types), 2)).copy(),
        size=np.broadcast_to(size[None], (HISTORY_STEPS, len(types), 2)).copy(),
    )
    context = scenario_map.context(ego_now[:2], radius_m, grid.route_roadblock_ids, grid.light_states)
    return Scene(ego, agents, context, grid.route_roadblock_ids)
