"""Named indices of GameFormer-Planner's input tensors (the last axis of each)."""

from __future__ import annotations

from enum import IntEnum


class EgoFeature(IntEnum):
    """``ego_agent_past (T, 7)``: rear-axle pose in the current ego frame; velocity and acceleration in the body
    frame of that time step (nuPlan's ``rear_axle_velocity_2d`` / ``rear_axle_acceleration_2d``)."""

    X = 0
    Y = 1
    HEADING = 2
    VX = 3
    VY = 4
    AX = 5
    AY = 6


class NeighborFeature(IntEnum):
    """``neighbor_agents_past (20, T, 11)``: box centre pose, velocity and yaw rate in the current ego frame, box size,
    one-hot type (the devkit's ``AgentFeatureIndex`` order, then vehicle / pedestrian / bicycle)."""

    X = 0
    Y = 1
    HEADING = 2
    VX = 3
    VY = 4
    YAW_RATE = 5
    LENGTH = 6
    WIDTH = 7
    VEHICLE = 8
    PEDESTRIAN = 9
    BICYCLE = 10


#: The agent types of the neighbours' one-hot (:class:`NeighborFeature` ``VEHICLE`` .. ``BICYCLE``), in its order ...
AGENT_TYPE_NAMES = ("vehicle", "pedestrian", "bicycle")
#: ... and where it lies on the last axis of ``neighbor_agents_past``.
AGENT_TYPE_COLUMNS = slice(int(NeighborFeature.VEHICLE), int(NeighborFeature.BICYCLE) + 1)


class LaneFeature(IntEnum):
    """``map_lanes (40, 50, 7)``: centre-line points in the ego frame, segment heading, traffic light one-hot."""

    X = 0
    Y = 1
    HEADING = 2
    GREEN = 3
    YELLOW = 4
    RED = 5
    UNKNOWN = 6


class PolylineFeature(IntEnum):
    """``route_lanes (10, 50, 3)`` and ``map_crosswalks (5, 30, 3)``: points in the ego frame and segment heading."""

    X = 0
    Y = 1
    HEADING = 2


#: Names of the model's input tensors, in GameFormer-Planner's spelling.
INPUT_NAMES = ("ego_agent_past", "neighbor_agents_past", "map_lanes", "map_crosswalks", "route_lanes")
