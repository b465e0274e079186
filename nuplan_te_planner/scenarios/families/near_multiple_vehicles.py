"""near_multiple_vehicles: dense traffic on a three-lane road, 8-14 vehicles around the ego."""

from nuplan_te_planner.scenarios import geometry, layouts
from nuplan_te_planner.scenarios.families.common import ego, rng_for, spaced_positions, vehicle
from nuplan_te_planner.scenarios.map import MapBuilder
from nuplan_te_planner.scenarios.scenario import Scenario, build_scenario
from nuplan_te_planner.scenarios.traffic import Actor
from nuplan_te_planner.scene import AgentType

NAME = "near_multiple_vehicles"


def generate(seed: int) -> Scenario:
    rng = rng_for(NAME, seed)
    limit = float(rng.uniform(11.0, 14.0))
    builder = MapBuilder(speed_limit_mps=limit)
    road = layouts.road(builder, "r", geometry.straight((0.0, 0.0), float(rng.uniform(-3.1, 3.1)), 360.0), lanes=3)
    m = builder.build()
    flow = float(rng.uniform(5.0, 8.0))
    actors = []
    for lane in range(3):
        avoid = (20.0,) if lane == 0 else ()
        for s in spaced_positions(rng, int(rng.integers(3, 6)), 0.0, 90.0, 14.0, avoid=avoid):
            v = flow + float(rng.uniform(-1.0, 1.0))
            actors.append(vehicle(m, road.lane_path(lane), s, v, v + 0.5))
    # a cyclist in the right lane well ahead of the queue
    actors.append(
        Actor(AgentType.BICYCLE, m.path(road.lane_path(0)), 1.8, 0.7, 100.0 + float(rng.uniform(0, 20)), 5.0, 5.0)
    )
    return build_scenario(
        f"{NAME}_{seed}", NAME, seed, m, road.roadblocks, ego(m, road.lane_path(0), 20.0, flow, flow + 1.0), actors
    )
