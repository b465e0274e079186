"""Synth14: one scenario family per Test14 scenario type.

A family is a module of this package with ``NAME`` (the scenario type) and ``generate(seed) -> Scenario``; adding one
is a new module and one line in :data:`_MODULES`.
"""

from __future__ import annotations

import importlib
from typing import Callable, Dict

from nuplan_te_planner.scenarios.scenario import Scenario

_MODULES = (
    "behind_long_vehicle",
    "changing_lane",
    "following_lane_with_lead",
    "high_lateral_acceleration",
    "high_magnitude_speed",
    "low_magnitude_speed",
    "near_multiple_vehicles",
    "starting_left_turn",
    "starting_right_turn",
    "starting_straight_traffic_light_intersection_traversal",
    "stationary_in_traffic",
    "stopping_with_lead",
    "traversing_pickup_dropoff",
    "waiting_for_pedestrian_to_cross",
)

FAMILIES: Dict[str, Callable[[int], Scenario]] = {
    module.NAME: module.generate for module in (importlib.import_module(f"{__name__}.{name}") for name in _MODULES)
}


def generate(scenario_type: str, seed: int) -> Scenario:
    """One scenario of a family; the same (type, seed) always gives the same scenario."""
    if scenario_type not in FAMILIES:
        raise KeyError(f"unknown scenario type {scenario_type!r}; known: {sorted(FAMILIES)}")
    return FAMILIES[scenario_type](seed)
