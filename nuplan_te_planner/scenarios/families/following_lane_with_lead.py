"""following_lane_with_lead: the ego follows a slower lead vehicle in its lane on a two-lane road."""

from nuplan_te_planner.scenarios import geometry, layouts
from nuplan_te_planner.scenarios.families.common import ego, rng_for, spaced_positions, vehicle
from nuplan_te_planner.scenarios.map import MapBuilder
from nuplan_te_planner.scenarios.scenario import Scenario, build_scenario

NAME = "following_lane_with_lead"


def generate(seed: int) -> Scenario:
    rng = rng_for(NAME, seed)
    limit = float(rng.uniform(11.0, 15.0))
    builder = MapBuilder(speed_limit_mps=limit)
    heading = float(rng.uniform(-3.1, 3.1))
    road = layouts.road(builder, "r", geometry.straight((0.0, 0.0), heading, 420.0), lanes=2)
    m = builder.build()
    lane0, lane1 = road.lane_path(0), road.lane_path(1)
    ego_speed = float(rng.uniform(7.0, 10.0))
    lead_gap = float(rng.uniform(22.0, 40.0))
    lead_speed = ego_speed - float(rng.uniform(1.0, 3.0))
    actors = [vehicle(m, lane0, 20.0 + lead_gap, lead_speed, lead_speed)]
    for s in spaced_positions(rng, int(rng.integers(1, 4)), 0.0, 150.0, 15.0):
        speed = float(rng.uniform(8.0, limit))
        actors.append(vehicle(m, lane1, s, speed, speed))
    return build_scenario(
        f"{NAME}_{seed}", NAME, seed, m, road.roadblocks, ego(m, lane0, 20.0, ego_speed, limit * 0.95), actors
    )
