"""changing_lane: the ego changes from the right to the left lane to pass a slow vehicle, into a gap."""

from nuplan_te_planner.scenarios import geometry, layouts
from nuplan_te_planner.scenarios.families.common import ego, rng_for, vehicle
from nuplan_te_planner.scenarios.map import MapBuilder
from nuplan_te_planner.scenarios.scenario import Scenario, build_scenario
from nuplan_te_planner.scenarios.traffic import Actor
from nuplan_te_planner.scene import AgentType

NAME = "changing_lane"


def generate(seed: int) -> Scenario:
    rng = rng_for(NAME, seed)
    limit = float(rng.uniform(12.0, 15.0))
    builder = MapBuilder(speed_limit_mps=limit)
    road = layouts.road(builder, "r", geometry.straight((0.0, 0.0), float(rng.uniform(-3.1, 3.1)), 400.0), lanes=2)
    m = builder.build()
    speed = float(rng.uniform(8.0, 11.0))
    change_at = 20.0 + speed * float(rng.uniform(4.0, 6.0))
    path = geometry.blend(
        m.path(road.lane_path(0)), m.path(road.lane_path(1)), change_at, float(rng.uniform(30.0, 45.0))
    )
    slow_s = change_at + float(rng.uniform(25.0, 40.0))
    if rng.random() < 0.5:  # a cyclist to pass
        slow = Actor(AgentType.BICYCLE, m.path(road.lane_path(0)), 1.8, 0.7, slow_s, 4.5, 4.5)
    else:
        slow = vehicle(m, road.lane_path(0), slow_s, 4.0, 4.0)
    behind = vehicle(m, road.lane_path(1), float(rng.uniform(0.0, 5.0)), speed, speed)
    ahead_speed = limit * 0.95
    ahead = vehicle(m, road.lane_path(1), change_at + float(rng.uniform(35.0, 60.0)), ahead_speed, ahead_speed)
    return build_scenario(
        f"{NAME}_{seed}",
        NAME,
        seed,
        m,
        road.roadblocks,
        ego(m, road.lane_path(0), 20.0, speed, limit * 0.95, path_xy=path),
        [slow, behind, ahead],
    )
