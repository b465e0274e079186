"""traversing_pickup_dropoff: the ego passes a pick-up area where cars stand at the kerb and one pulls out."""

import numpy as np

from nuplan_te_planner.scenarios import geometry, layouts
from nuplan_te_planner.scenarios.families.common import ego, rng_for, static_object, vehicle
from nuplan_te_planner.scenarios.map import MapBuilder
from nuplan_te_planner.scenarios.scenario import Scenario, build_scenario
from nuplan_te_planner.scene import AgentType

NAME = "traversing_pickup_dropoff"


def generate(seed: int) -> Scenario:
    rng = rng_for(NAME, seed)
    limit = float(rng.uniform(7.0, 10.0))
    builder = MapBuilder(speed_limit_mps=limit)
    heading = float(rng.uniform(-3.1, 3.1))
    direction = np.array([np.cos(heading), np.sin(heading)])
    right = np.array([direction[1], -direction[0]])
    road = layouts.road(builder, "r", geometry.straight((0.0, 0.0), heading, 260.0), lanes=1)
    start, length = float(rng.uniform(50.0, 70.0)), float(rng.uniform(30.0, 45.0))
    a = direction * start + right * 1.75
    b = direction * (start + length) + right * 1.75
    builder.carpark(np.array([a, b, b + right * 6.0, a + right * 6.0]))
    m = builder.build()
    actors = []
    for k in range(int(rng.integers(2, 4))):  # parked cars in the bay
        x = start + 4.0 + k * float(rng.uniform(7.0, 9.0))
        if x < start + length - 3.0:
            actors.append(static_object(direction * x + right * 4.5, heading, 4.6, 1.9, AgentType.VEHICLE))
    actors.append(static_object(direction * (start + length - 1.5) + right * 3.0))  # a cone at the bay's exit
    speed = float(rng.uniform(5.0, 7.0))
    pull_out = float(rng.uniform(4.0, 7.0))  # log time at which the kerbside car leaves
    kerb_s = start + length + float(rng.uniform(5.0, 15.0))
    actors.append(vehicle(m, road.lane_path(0), kerb_s, 0.0, limit * 0.8, stops=[(kerb_s, pull_out)]))
    return build_scenario(
        f"{NAME}_{seed}", NAME, seed, m, road.roadblocks, ego(m, road.lane_path(0), 20.0, speed, limit * 0.9), actors
    )
