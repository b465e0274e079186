"""A four-way junction scenario: the ego enters from the south arm and makes a given movement."""

from __future__ import annotations

from nuplan_te_planner.scenarios import layouts
from nuplan_te_planner.scenarios.families.common import ego, pedestrian, rng_for, spaced_positions, vehicle
from nuplan_te_planner.scenarios.map import MapBuilder
from nuplan_te_planner.scenarios.scenario import LOG_STATES, Scenario, build_scenario, light_cycle
from nuplan_te_planner.scene import TrafficLightStatus


def junction_scenario(name: str, seed: int, movement: str, lights: bool, pedestrians: bool = False) -> Scenario:
    rng = rng_for(name, seed)
    limit = float(rng.uniform(10.0, 13.0))
    builder = MapBuilder(speed_limit_mps=limit)
    arm = 90.0
    j = layouts.junction(builder, arm_length_m=arm, center=rng.uniform(-200.0, 200.0, size=2), lights=lights)
    m = builder.build()
    ego_path = j.lane_path("S", movement)
    # the ego starts slowly (or from rest) near the stop line: "starting" a turn or a traversal
    ego_s = arm - float(rng.uniform(12.0, 25.0))
    ego_speed = float(rng.uniform(0.0, 3.0))
    ego_actor = ego(m, ego_path, ego_s, ego_speed, limit * 0.8)
    actors = []
    light_states = {}
    steps = LOG_STATES
    if lights:
        green_at = float(rng.uniform(4.0, 6.0))  # log time the south / north approaches turn green
        ns = light_cycle(steps, [(0.0, TrafficLightStatus.RED), (green_at, TrafficLightStatus.GREEN)])
        ew = light_cycle(
            steps,
            [
                (0.0, TrafficLightStatus.GREEN),
                (green_at - 3.0, TrafficLightStatus.YELLOW),
                (green_at - 0.5, TrafficLightStatus.RED),
            ],
        )
        for (a, _), lane_id in j.connectors.items():
            light_states[lane_id] = ns if a in ("N", "S") else ew
        for s in spaced_positions(rng, 2, 20.0, arm - 20.0, 15.0):  # cross traffic that must stop on red
            actors.append(vehicle(m, j.lane_path("E", "straight"), s, 8.0, limit * 0.8, priority=1))
    # oncoming (from the north) and crossing (from the west) traffic with the right of way
    for s in spaced_positions(rng, int(rng.integers(1, 3)), 10.0, arm - 15.0, 25.0):
        actors.append(vehicle(m, j.lane_path("N", "straight"), s, 8.0, limit * 0.85, priority=2))
    for s in spaced_positions(rng, int(rng.integers(0, 2)), 10.0, arm - 30.0, 25.0):
        actors.append(vehicle(m, j.lane_path("W", "straight"), s, 8.0, limit * 0.85, priority=2 if lights else 1))
    if pedestrians:
        exit_arm = layouts.Junction.turn("S", movement)
        ring = j.crosswalks[exit_arm]
        mid_a, mid_b = (ring[0] + ring[1]) / 2, (ring[2] + ring[3]) / 2
        actors.append(pedestrian(mid_a, mid_b, float(rng.uniform(1.1, 1.4)), float(rng.uniform(3.0, 6.0))))
    return build_scenario(f"{name}_{seed}", name, seed, m, j.route("S", movement), ego_actor, actors, light_states)
