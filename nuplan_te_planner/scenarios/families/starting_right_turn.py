"""starting_right_turn: the ego starts a right turn, yielding to crossing traffic and a pedestrian."""

from nuplan_te_planner.scenarios.families.junction_common import junction_scenario
from nuplan_te_planner.scenarios.scenario import Scenario

NAME = "starting_right_turn"


def generate(seed: int) -> Scenario:
    return junction_scenario(NAME, seed, movement="right", lights=False, pedestrians=True)
