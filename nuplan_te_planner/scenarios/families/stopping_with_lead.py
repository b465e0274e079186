"""stopping_with_lead: the lead vehicle brakes to a stop and stays; the ego stops behind it."""

from nuplan_te_planner.scenarios import geometry, layouts
from nuplan_te_planner.scenarios.families.common import ego, rng_for, vehicle
from nuplan_te_planner.scenarios.map import MapBuilder
from nuplan_te_planner.scenarios.scenario import Scenario, build_scenario

NAME = "stopping_with_lead"


def generate(seed: int) -> Scenario:
    rng = rng_for(NAME, seed)
    limit = float(rng.uniform(10.0, 14.0))
    builder = MapBuilder(speed_limit_mps=limit)
    road = layouts.road(builder, "r", geometry.straight((0.0, 0.0), float(rng.uniform(-3.1, 3.1)), 300.0), lanes=1)
    m = builder.build()
    lane = road.lane_path(0)
    speed = float(rng.uniform(7.0, 10.0))
    lead_s = 20.0 + float(rng.uniform(20.0, 30.0))
    stop_at = lead_s + float(rng.uniform(45.0, 75.0))
    lead = vehicle(m, lane, lead_s, speed, speed, stops=[(stop_at, 1e9)])
    return build_scenario(
        f"{NAME}_{seed}", NAME, seed, m, road.roadblocks, ego(m, lane, 20.0, speed, limit * 0.95), [lead]
    )
