"""starting_left_turn: the ego starts an unprotected left turn, yielding to oncoming traffic."""

from nuplan_te_planner.scenarios.families.junction_common import junction_scenario
from nuplan_te_planner.scenarios.scenario import Scenario

NAME = "starting_left_turn"


def generate(seed: int) -> Scenario:
    return junction_scenario(NAME, seed, movement="left", lights=False, pedestrians=False)
