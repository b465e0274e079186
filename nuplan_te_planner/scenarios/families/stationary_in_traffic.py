"""stationary_in_traffic: the ego waits in a queue of stopped vehicles that only starts to move near the end."""

from nuplan_te_planner.scenarios import geometry, layouts
from nuplan_te_planner.scenarios.families.common import ego, rng_for, vehicle
from nuplan_te_planner.scenarios.map import MapBuilder
from nuplan_te_planner.scenarios.scenario import Scenario, build_scenario

NAME = "stationary_in_traffic"


def generate(seed: int) -> Scenario:
    rng = rng_for(NAME, seed)
    limit = float(rng.uniform(10.0, 13.0))
    builder = MapBuilder(speed_limit_mps=limit)
    road = layouts.road(builder, "r", geometry.straight((0.0, 0.0), float(rng.uniform(-3.1, 3.1)), 260.0), lanes=2)
    m = builder.build()
    release = float(rng.uniform(13.0, 17.0))  # log time at which the queue moves again
    queue = []
    s = 20.0 + float(rng.uniform(9.0, 12.0))
    for _ in range(int(rng.integers(2, 5))):
        queue.append(vehicle(m, road.lane_path(0), s, 0.0, 8.0, stops=[(s, release)]))
        s += float(rng.uniform(7.0, 9.0))
    side = [
        vehicle(m, road.lane_path(1), float(x), 0.0, 8.0, stops=[(float(x), release + 1.0)])
        for x in (15.0 + float(rng.uniform(0, 4)), 30.0 + float(rng.uniform(0, 4)))
    ]
    return build_scenario(
        f"{NAME}_{seed}", NAME, seed, m, road.roadblocks, ego(m, road.lane_path(0), 20.0, 0.0, 8.0), queue + side
    )
