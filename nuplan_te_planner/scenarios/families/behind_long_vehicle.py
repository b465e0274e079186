"""behind_long_vehicle: the ego drives behind a slow bus or truck (10-16 m long)."""

from nuplan_te_planner.scenarios import geometry, layouts
from nuplan_te_planner.scenarios.families.common import ego, rng_for, vehicle
from nuplan_te_planner.scenarios.map import MapBuilder
from nuplan_te_planner.scenarios.scenario import Scenario, build_scenario

NAME = "behind_long_vehicle"


def generate(seed: int) -> Scenario:
    rng = rng_for(NAME, seed)
    limit = float(rng.uniform(10.0, 14.0))
    builder = MapBuilder(speed_limit_mps=limit)
    road = layouts.road(builder, "r", geometry.straight((0.0, 0.0), float(rng.uniform(-3.1, 3.1)), 320.0), lanes=2)
    m = builder.build()
    length = float(rng.uniform(10.0, 16.0))
    truck_speed = float(rng.uniform(4.0, 7.0))
    truck = vehicle(
        m,
        road.lane_path(0),
        20.0 + float(rng.uniform(18.0, 28.0)) + length / 2,
        truck_speed,
        truck_speed,
        length_m=length,
        width_m=2.6,
    )
    oncoming_free = vehicle(m, road.lane_path(1), float(rng.uniform(0.0, 10.0)), 11.0, 11.0)
    return build_scenario(
        f"{NAME}_{seed}",
        NAME,
        seed,
        m,
        road.roadblocks,
        ego(m, road.lane_path(0), 20.0, truck_speed + 1.0, limit * 0.9),
        [truck, oncoming_free],
    )
