"""waiting_for_pedestrian_to_cross: pedestrians cross at a zebra crossing ahead; the ego stops and waits for them."""

import numpy as np

from nuplan_te_planner.scenarios import geometry, layouts
from nuplan_te_planner.scenarios.families.common import ego, pedestrian, rng_for
from nuplan_te_planner.scenarios.map import MapBuilder
from nuplan_te_planner.scenarios.scenario import Scenario, build_scenario

NAME = "waiting_for_pedestrian_to_cross"


def generate(seed: int) -> Scenario:
    rng = rng_for(NAME, seed)
    limit = float(rng.uniform(9.0, 12.0))
    builder = MapBuilder(speed_limit_mps=limit)
    heading = float(rng.uniform(-3.1, 3.1))
    direction = np.array([np.cos(heading), np.sin(heading)])
    left = np.array([-direction[1], direction[0]])
    road = layouts.road(builder, "r", geometry.straight((0.0, 0.0), heading, 240.0), lanes=2)
    speed = float(rng.uniform(6.0, 9.0))
    cross_s = 20.0 + speed * 3.0 + float(rng.uniform(25.0, 40.0))
    a = direction * (cross_s - 1.5) - left * 3.0
    b = direction * (cross_s + 1.5) - left * 3.0
    builder.crosswalk(np.array([a, b, b + left * 10.0, a + left * 10.0]))
    m = builder.build()
    arrival = (cross_s - 20.0) / speed  # log time at which the ego would reach the crossing without stopping
    actors = []
    for k in range(int(rng.integers(1, 4))):
        from_left = bool(rng.random() < 0.5)
        offset = direction * (cross_s - 1.0 + k + float(rng.uniform(-0.2, 0.2)))  # 1 m apart along the crossing
        p_left, p_right = offset + left * 7.5, offset - left * 3.5
        start, end = (p_left, p_right) if from_left else (p_right, p_left)
        # they step out while the ego is still 4-6 s away, so that it can stop comfortably
        set_off = max(arrival - float(rng.uniform(4.0, 6.0)), 0.5) + 1.5 * k
        actors.append(pedestrian(start, end, float(rng.uniform(1.1, 1.5)), set_off))
    return build_scenario(
        f"{NAME}_{seed}", NAME, seed, m, road.roadblocks, ego(m, road.lane_path(0), 20.0, speed, limit * 0.9), actors
    )
