"""high_magnitude_speed: fast driving (20-27 m/s) on a three-lane expressway with sparse traffic."""

from nuplan_te_planner.scenarios import geometry, layouts
from nuplan_te_planner.scenarios.families.common import ego, rng_for, spaced_positions, vehicle
from nuplan_te_planner.scenarios.map import MapBuilder
from nuplan_te_planner.scenarios.scenario import Scenario, build_scenario

NAME = "high_magnitude_speed"


def generate(seed: int) -> Scenario:
    rng = rng_for(NAME, seed)
    limit = float(rng.uniform(24.0, 29.0))
    builder = MapBuilder(speed_limit_mps=limit)
    road = layouts.road(
        builder, "r", geometry.straight((0.0, 0.0), float(rng.uniform(-3.1, 3.1)), 620.0), lanes=3, block_length_m=80.0
    )
    m = builder.build()
    speed = float(rng.uniform(20.0, limit - 1.0))
    actors = []
    for lane in (1, 2):
        for s in spaced_positions(rng, int(rng.integers(0, 3)), 0.0, 250.0, 40.0):
            v = float(rng.uniform(18.0, limit))
            actors.append(vehicle(m, road.lane_path(lane), s, v, v))
    lead_speed = float(rng.uniform(speed, limit))
    actors.append(vehicle(m, road.lane_path(0), 20.0 + float(rng.uniform(50.0, 80.0)), lead_speed, lead_speed))
    return build_scenario(
        f"{NAME}_{seed}", NAME, seed, m, road.roadblocks, ego(m, road.lane_path(0), 20.0, speed, limit * 0.95), actors
    )
