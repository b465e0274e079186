"""starting_straight_traffic_light_intersection_traversal: the ego waits at a red light, then goes straight on green."""

from nuplan_te_planner.scenarios.families.junction_common import junction_scenario
from nuplan_te_planner.scenarios.scenario import Scenario

NAME = "starting_straight_traffic_light_intersection_traversal"


def generate(seed: int) -> Scenario:
    return junction_scenario(NAME, seed, movement="straight", lights=True, pedestrians=False)
