"""high_lateral_acceleration: a sharp bend (radius 25-45 m) taken at 7-10 m/s on a two-lane road."""

import numpy as np

from nuplan_te_planner.scenarios import geometry, layouts
from nuplan_te_planner.scenarios.families.common import ego, rng_for, vehicle
from nuplan_te_planner.scenarios.map import MapBuilder
from nuplan_te_planner.scenarios.scenario import Scenario, build_scenario

NAME = "high_lateral_acceleration"


def generate(seed: int) -> Scenario:
    rng = rng_for(NAME, seed)
    limit = float(rng.uniform(10.0, 12.0))
    builder = MapBuilder(speed_limit_mps=limit)
    heading = float(rng.uniform(-3.1, 3.1))
    radius = float(rng.uniform(25.0, 45.0))
    angle = float(rng.uniform(np.pi / 2, 2.2)) * float(rng.choice([-1.0, 1.0]))
    first = geometry.straight((0.0, 0.0), heading, 70.0)
    bend = geometry.arc(first[-1], heading, radius, angle)
    last = geometry.straight(bend[-1], heading + angle, 120.0)
    road = layouts.road(builder, "r", geometry.join(first, bend, last), lanes=2, block_length_m=40.0)
    m = builder.build()
    speed = float(rng.uniform(7.0, 9.0))
    follower = vehicle(m, road.lane_path(0), 2.0, speed, speed)
    return build_scenario(
        f"{NAME}_{seed}",
        NAME,
        seed,
        m,
        road.roadblocks,
        ego(m, road.lane_path(0), 20.0, speed, min(limit, float(np.sqrt(3.0 * radius)))),
        [follower],
    )
