"""low_magnitude_speed: slow driving (2-5 m/s) on a narrow low-speed street behind slow traffic."""

from nuplan_te_planner.scenarios import geometry, layouts
from nuplan_te_planner.scenarios.families.common import ego, rng_for, vehicle
from nuplan_te_planner.scenarios.map import MapBuilder
from nuplan_te_planner.scenarios.scenario import Scenario, build_scenario

NAME = "low_magnitude_speed"


def generate(seed: int) -> Scenario:
    rng = rng_for(NAME, seed)
    limit = float(rng.uniform(5.0, 8.0))
    builder = MapBuilder(lane_width_m=3.2, speed_limit_mps=limit)
    road = layouts.road(builder, "r", geometry.straight((0.0, 0.0), float(rng.uniform(-3.1, 3.1)), 200.0), lanes=1)
    m = builder.build()
    lead_speed = float(rng.uniform(2.0, 4.0))
    lead = vehicle(m, road.lane_path(0), 20.0 + float(rng.uniform(12.0, 20.0)), lead_speed, lead_speed)
    return build_scenario(
        f"{NAME}_{seed}",
        NAME,
        seed,
        m,
        road.roadblocks,
        ego(m, road.lane_path(0), 20.0, lead_speed, limit * 0.9),
        [lead],
    )
