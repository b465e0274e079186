"""The devkit-free description of one planning moment.

Everything is in the **global frame** (metres, seconds, radians, headings counter-clockwise from +x) and uses numpy.
The nuPlan adapter (``nuplan_te_planner.devkit``) and the built-in scenario suite both produce a :class:`Scene`; the
feature builder (:mod:`nuplan_te_planner.features`) turns it into the model's ego-frame tensors.

Time axes run oldest first; the last entry is the current moment. Histories are sampled at 0.1 s (nuPlan's simulation
rate); 21 steps (2 s of past plus the present) is what GameFormer reads.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum
from typing import Iterable, Optional, Sequence, Tuple

import numpy as np


class AgentType(IntEnum):
    """Kinds of tracked objects. GameFormer's features use the first three; the scorer uses all."""

    VEHICLE = 0
    PEDESTRIAN = 1
    BICYCLE = 2
    STATIC_OBJECT = 3  # cones, barriers, signs, generic objects


class TrafficLightStatus(IntEnum):
    """Traffic light state of a lane connector; the values are nuPlan's ``TrafficLightStatusType``."""

    GREEN = 0
    YELLOW = 1
    RED = 2
    UNKNOWN = 3


def _as_float(array: object, shape_tail: Tuple[int, ...], name: str) -> np.ndarray:
    out = np.asarray(array, dtype=np.float64)
    if out.ndim != 1 + len(shape_tail) or tuple(out.shape[1:]) != shape_tail:
        raise ValueError(f"{name} must have shape (n, {', '.join(map(str, shape_tail))}), got {out.shape}")
    return out


@dataclass(frozen=True)
class PolylineSet:
    """A ragged set of polylines (or polygon rings) stored flat: element ``i`` is ``points_xy[starts[i]:starts[i+1]]``.

    :param points_xy: ``(P, 2)`` all points, global frame [m].
    :param starts: ``(E + 1,)`` int offsets, ``starts[0] == 0`` and ``starts[-1] == P``.
    """

    points_xy: np.ndarray
    starts: np.ndarray

    def __post_init__(self) -> None:
        points = _as_float(self.points_xy, (2,), "points_xy")
        starts = np.asarray(self.starts, dtype=np.int64)
        if starts.ndim != 1 or starts.size == 0 or starts[0] != 0 or starts[-1] != len(points):
            raise ValueError("starts must begin at 0 and end at the number of points")
        if np.any(np.diff(starts) < 1):
            raise ValueError("every polyline needs at least one point")
        object.__setattr__(self, "points_xy", points)
        object.__setattr__(self, "starts", starts)

    @classmethod
    def from_arrays(cls, polylines: Iterable[object]) -> PolylineSet:
        """Build from a sequence of ``(P_i, 2)`` arrays."""
        arrays = [_as_float(p, (2,), "polyline") for p in polylines]
        if not arrays:
            return cls.empty()
        starts = np.concatenate([[0], np.cumsum([len(a) for a in arrays])])
        return cls(np.concatenate(arrays, axis=0), starts)

    @classmethod
    def empty(cls) -> PolylineSet:
        return cls(np.zeros((0, 2)), np.zeros(1, dtype=np.int64))

    def __len__(self) -> int:
        return len(self.starts) - 1

    @property
    def lengths(self) -> np.ndarray:
        """``(E,)`` number of points of each element."""
        return np.diff(self.starts)

    @property
    def element_index(self) -> np.ndarray:
        """``(P,)`` the element each point belongs to."""
        return np.repeat(np.arange(len(self)), self.lengths)

    def element(self, i: int) -> np.ndarray:
        return self.points_xy[self.starts[i] : self.starts[i + 1]]

    def subset(self, indices: Sequence[int]) -> PolylineSet:
        """The elements at ``indices``, in that order."""
        return PolylineSet.from_arrays([self.element(int(i)) for i in indices])

    def min_distance_to(self, point_xy: np.ndarray) -> np.ndarray:
        """``(E,)`` distance [m] from ``point_xy`` to the nearest *point* of each element (vectorised)."""
        if len(self) == 0:
            return np.zeros(0)
        d = np.linalg.norm(self.points_xy - np.asarray(point_xy, dtype=np.float64)[:2], axis=1)
        return np.minimum.reduceat(d, self.starts[:-1])


@dataclass(frozen=True)
class EgoHistory:
    """The ego's past and present at its **rear axle** (nuPlan's reference point).

    :param time_s: ``(T,)`` timestamps [s], increasing.
    :param pose: ``(T, 3)`` rear-axle x [m], y [m], heading [rad], global frame.
    :param velocity_body: ``(T, 2)`` rear-axle velocity [m/s] in the ego's own body frame at that time
        (longitudinal, lateral), as nuPlan's ``rear_axle_velocity_2d``.
    :param acceleration_body: ``(T, 2)`` rear-axle acceleration [m/s^2], body frame, as ``rear_axle_acceleration_2d``.
    :param steering_angle: optional ``(T,)`` front tyre steering angle [rad] (nuPlan's ``tire_steering_angle``);
        where None the controller estimates it from the yaw rate.
    """

    time_s: np.ndarray
    pose: np.ndarray
    velocity_body: np.ndarray
    acceleration_body: np.ndarray
    steering_angle: Optional[np.ndarray] = None

    def __post_init__(self) -> None:
        time_s = np.asarray(self.time_s, dtype=np.float64)
        pose = _as_float(self.pose, (3,), "ego pose")
        velocity = _as_float(self.velocity_body, (2,), "ego velocity_body")
        acceleration = _as_float(self.acceleration_body, (2,), "ego acceleration_body")
        n = len(time_s)
        if n == 0 or time_s.ndim != 1 or not (len(pose) == len(velocity) == len(acceleration) == n):
            raise ValueError(
                f"ego history arrays must share a non-empty time axis: {n}, {len(pose)}, "
                f"{len(velocity)}, {len(acceleration)}"
            )
        if np.any(np.diff(time_s) <= 0):
            raise ValueError("ego history timestamps must increase")
        if self.steering_angle is not None:
            steering = np.asarray(self.steering_angle, dtype=np.float64).reshape(-1)
            if len(steering) != n:
                raise ValueError(f"ego steering_angle must have {n} entries, got {len(steering)}")
            object.__setattr__(self, "steering_angle", steering)
        for name, value in (
            ("time_s", time_s),
            ("pose", pose),
            ("velocity_body", velocity),
            ("acceleration_body", acceleration),
        ):
            object.__setattr__(self, name, value)

    @property
    def current_pose(self) -> np.ndarray:
        """``(3,)`` current rear-axle pose, global frame."""
        return self.pose[-1]


@dataclass(frozen=True)
class AgentsHistory:
    """Other agents over the same time axis as the ego history. ``A`` agents, ``T`` steps.

    :param track_tokens: ``A`` unique track identifiers.
    :param agent_type: ``(A,)`` :class:`AgentType` values.
    :param observed: ``(T, A)`` bool, whether the agent was observed at that step. Agents not observed at the last
        step are not present now. Entries of unobserved steps are ignored (they may be NaN).
    :param pose: ``(T, A, 3)`` box centre x [m], y [m], heading [rad], global frame.
    :param velocity: ``(T, A, 2)`` velocity [m/s], global frame.
    :param size: ``(T, A, 2)`` box length [m], width [m].
    """

    track_tokens: Tuple[str, ...]
    agent_type: np.ndarray
    observed: np.ndarray
    pose: np.ndarray
    velocity: np.ndarray
    size: np.ndarray

    def __post_init__(self) -> None:
        tokens = tuple(str(t) for t in self.track_tokens)
        a = len(tokens)
        if len(set(tokens)) != a:
            raise ValueError("track tokens must be unique")
        agent_type = np.asarray(self.agent_type, dtype=np.int64).reshape(a)
        observed = np.asarray(self.observed, dtype=bool)
        if observed.ndim != 2 or observed.shape[1] != a:
            raise ValueError(f"observed must be (T, {a}), got {observed.shape}")
        t = observed.shape[0]
        pose = np.asarray(self.pose, dtype=np.float64).reshape(t, a, 3)
        velocity = np.asarray(self.velocity, dtype=np.float64).reshape(t, a, 2)
        size = np.asarray(self.size, dtype=np.float64).reshape(t, a, 2)
        if a and not np.isin(agent_type, [int(x) for x in AgentType]).all():
            raise ValueError(f"unknown agent types: {sorted(set(agent_type.tolist()) - set(map(int, AgentType)))}")
        for name, value in (
            ("track_tokens", tokens),
            ("agent_type", agent_type),
            ("observed", observed),
            ("pose", pose),
            ("velocity", velocity),
            ("size", size),
        ):
            object.__setattr__(self, name, value)

    @classmethod
    def empty(cls, steps: int) -> AgentsHistory:
        return cls(
            (),
            np.zeros(0),
            np.zeros((steps, 0), bool),
            np.zeros((steps, 0, 3)),
            np.zeros((steps, 0, 2)),
            np.zeros((steps, 0, 2)),
        )

    def __len__(self) -> int:
        return len(self.track_tokens)

    @property
    def steps(self) -> int:
        return self.observed.shape[0]


@dataclass(frozen=True)
class LaneSet:
    """Lanes and lane connectors near the ego.

    :param ids: ``E`` map ids (lane connector ids are the ones traffic lights refer to).
    :param centerlines: their baseline paths, global frame [m], in driving direction.
    :param traffic_light: ``(E,)`` :class:`TrafficLightStatus`; UNKNOWN for lanes without a light.
    :param on_route: ``(E,)`` bool, the element is an interior lane of a route roadblock.
    :param is_connector: ``(E,)`` bool, lane connector (inside an intersection) rather than lane.
    :param speed_limit_mps: ``(E,)`` [m/s], NaN where unknown.
    :param roadblock_ids: ``E`` id of the roadblock (lane group) or roadblock connector holding each element.
    :param polygons: optional exterior rings of the lane polygons (for the scorer), same order.
    :param successor_ids: optional, per element the ids of the elements it leads into (nuPlan's outgoing edges).
        Where it is None the scorer infers connectivity from the geometry (an element whose first centreline point
        lies within 0.5 m of another's last point, heading within 45 degrees, follows it).
    """

    ids: Tuple[str, ...]
    centerlines: PolylineSet
    traffic_light: np.ndarray
    on_route: np.ndarray
    is_connector: np.ndarray
    speed_limit_mps: np.ndarray
    roadblock_ids: Tuple[str, ...]
    polygons: Optional[PolylineSet] = None
    successor_ids: Optional[Tuple[Tuple[str, ...], ...]] = None

    def __post_init__(self) -> None:
        e = len(self.centerlines)
        ids = tuple(str(i) for i in self.ids)
        roadblocks = tuple(str(i) for i in self.roadblock_ids)
        if len(ids) != e or len(roadblocks) != e:
            raise ValueError(f"lane ids ({len(ids)}) and roadblock ids ({len(roadblocks)}) must match {e} centerlines")
        lights = np.asarray(self.traffic_light, dtype=np.int64).reshape(e)
        if e and not np.isin(lights, [int(x) for x in TrafficLightStatus]).all():
            raise ValueError("traffic_light values must be TrafficLightStatus values")
        if self.polygons is not None and len(self.polygons) != e:
            raise ValueError("lane polygons must match the centerlines one to one")
        if self.successor_ids is not None:
            if len(self.successor_ids) != e:
                raise ValueError(f"successor_ids must hold one tuple per element ({e}), got {len(self.successor_ids)}")
            object.__setattr__(self, "successor_ids", tuple(tuple(str(i) for i in s) for s in self.successor_ids))
        for name, value in (
            ("ids", ids),
            ("roadblock_ids", roadblocks),
            ("traffic_light", lights),
            ("on_route", np.asarray(self.on_route, dtype=bool).reshape(e)),
            ("is_connector", np.asarray(self.is_connector, dtype=bool).reshape(e)),
            ("speed_limit_mps", np.asarray(self.speed_limit_mps, dtype=np.float64).reshape(e)),
        ):
            object.__setattr__(self, name, value)

    @classmethod
    def empty(cls) -> LaneSet:
        return cls((), PolylineSet.empty(), np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0), ())

    def __len__(self) -> int:
        return len(self.ids)


@dataclass(frozen=True)
class MapContext:
    """Map elements near the ego, global frame.

    :param lanes: lanes and lane connectors (GameFormer's LANE and, through ``on_route``, ROUTE_LANES layers).
    :param crosswalks: crosswalk polygon exterior rings.
    :param drivable_area: exterior rings of the drivable-area polygons (road segments, intersections, car parks).
    :param stop_lines: stop-line polygon rings.
    """

    lanes: LaneSet = field(default_factory=LaneSet.empty)
    crosswalks: PolylineSet = field(default_factory=PolylineSet.empty)
    drivable_area: PolylineSet = field(default_factory=PolylineSet.empty)
    stop_lines: PolylineSet = field(default_factory=PolylineSet.empty)


@dataclass(frozen=True)
class Scene:
    """One planning moment: the ego, the other agents, the map around the ego and the route.

    :param ego: ego history (the last step is now).
    :param agents: other agents on the same time axis.
    :param map: map elements near the ego.
    :param route_roadblock_ids: the route as roadblock / roadblock-connector ids, in driving order.
    :param iteration: simulation step index (0 for a standalone scene).
    """

    ego: EgoHistory
    agents: AgentsHistory
    map: MapContext = field(default_factory=MapContext)
    route_roadblock_ids: Tuple[str, ...] = ()
    iteration: int = 0

    def __post_init__(self) -> None:
        if self.agents.steps != len(self.ego.time_s):
            raise ValueError(f"agents have {self.agents.steps} steps, the ego has {len(self.ego.time_s)}")
        object.__setattr__(self, "route_roadblock_ids", tuple(str(r) for r in self.route_roadblock_ids))

    @property
    def time_s(self) -> float:
        """Current time [s]."""
        return float(self.ego.time_s[-1])
