"""Built-in scenes and scenarios (devkit-free)."""

from nuplan_te_planner.scenarios.straight_road import AgentSpec, RoadSpec, build_road, make_scene, traffic_scene

__all__ = ["AgentSpec", "RoadSpec", "build_road", "make_scene", "traffic_scene"]
