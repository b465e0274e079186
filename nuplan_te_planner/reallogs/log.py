"""A recorded log in the core's types: every track over the whole log, the map, the light states.

Importers (:mod:`.scenarionet`, :mod:`.commonroad`) return a :class:`RecordedLog`; :mod:`.scenarios` cuts Synth14's
:class:`~nuplan_te_planner.scenarios.scenario.Scenario` windows from it. Global frame of the log (metres, seconds,
radians); tracks at their box centres; time at 0.1 s from the log's first step.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, Optional, Tuple

import numpy as np

from nuplan_te_planner.scenarios.map import ScenarioMap
from nuplan_te_planner.scene import AgentsHistory, AgentType

DT_S = 0.1
#: nuScenes' ego (a Renault Zoe): its logged pose is the rear axle, this far behind the box centre [m]
NUSCENES_EGO_REAR_AXLE_TO_CENTER_M = 1.3


class LogImportError(ValueError):
    """A log that cannot be imported (the message names the file and what is wrong)."""


@dataclass(frozen=True)
class RecordedLog:
    """One imported log.

    :param source: the dataset it comes from (``nuscenes``, ``waymo``, ``ngsim``, ... as the file says).
    :param path: the file it was read from. :param log_id: the log's own id.
    :param time_s: ``(T,)`` 0, 0.1, ... [s].
    :param tracks: every track (the logged ego too), box centres; unobserved steps hold the nearest observed state
        (``observed`` says which are real).
    :param map: the lanes and other map elements.
    :param lights: lane id -> ``(T,)`` :class:`~nuplan_te_planner.scene.TrafficLightStatus` per step.
    :param sdc_track: the logged ego's track token (None: no logged ego, e.g. NGSIM).
    :param notes: what the importer repaired or left out.
    """

    source: str
    path: str
    log_id: str
    time_s: np.ndarray
    tracks: AgentsHistory
    map: ScenarioMap
    lights: Dict[str, np.ndarray] = field(default_factory=dict)
    sdc_track: Optional[str] = None
    notes: Tuple[str, ...] = ()

    @property
    def steps(self) -> int:
        return len(self.time_s)


def hold_unobserved(values: np.ndarray, observed: np.ndarray) -> np.ndarray:
    """``values`` ``(T, A, ...)`` with every unobserved entry replaced by the agent's nearest earlier observed value
    (or, before its first observation, its first one); agents never observed get zeros."""
    t, a = observed.shape
    index = np.where(observed, np.arange(t)[:, None], -1)
    last = np.maximum.accumulate(index, axis=0)
    first = np.where(observed.any(0), np.argmax(observed, axis=0), 0)
    take = np.where(last >= 0, last, first[None])
    out = np.take_along_axis(values, take.reshape(t, a, *([1] * (values.ndim - 2))), axis=0)
    out = np.where(observed.any(0).reshape(1, a, *([1] * (values.ndim - 2))), out, 0.0)
    return out


def tracks_history(
    tokens, agent_type: np.ndarray, observed: np.ndarray, pose: np.ndarray, velocity: np.ndarray, size: np.ndarray
) -> AgentsHistory:
    """An :class:`AgentsHistory` of raw track arrays: non-finite entries count as unobserved, unobserved entries are
    held (:func:`hold_unobserved`), headings wrapped."""
    observed = np.asarray(observed, dtype=bool)
    pose = np.asarray(pose, dtype=np.float64)
    velocity = np.asarray(velocity, dtype=np.float64)
    size = np.asarray(size, dtype=np.float64)
    finite = np.isfinite(pose).all(-1) & np.isfinite(velocity).all(-1) & np.isfinite(size).all(-1)
    observed = observed & finite
    pose = hold_unobserved(np.nan_to_num(pose), observed)
    pose[..., 2] = np.angle(np.exp(1j * pose[..., 2]))
    return AgentsHistory(
        tuple(tokens),
        np.asarray(agent_type, dtype=np.int64),
        observed,
        pose,
        hold_unobserved(np.nan_to_num(velocity), observed),
        np.maximum(hold_unobserved(np.nan_to_num(size), observed), 0.1),
    )


AGENT_TYPES = {
    # ScenarioNet's ScenarioDescription types
    "VEHICLE": AgentType.VEHICLE,
    "PEDESTRIAN": AgentType.PEDESTRIAN,
    "CYCLIST": AgentType.BICYCLE,
    "TRAFFIC_CONE": AgentType.STATIC_OBJECT,
    "TRAFFIC_BARRIER": AgentType.STATIC_OBJECT,
    "TRAFFIC_OBJECT": AgentType.STATIC_OBJECT,
    # CommonRoad obstacle types
    "car": AgentType.VEHICLE,
    "truck": AgentType.VEHICLE,
    "bus": AgentType.VEHICLE,
    "motorcycle": AgentType.VEHICLE,
    "priorityVehicle": AgentType.VEHICLE,
    "taxi": AgentType.VEHICLE,
    "bicycle": AgentType.BICYCLE,
    "pedestrian": AgentType.PEDESTRIAN,
    "parkedVehicle": AgentType.STATIC_OBJECT,
    "constructionZone": AgentType.STATIC_OBJECT,
    "roadBoundary": AgentType.STATIC_OBJECT,
    "building": AgentType.STATIC_OBJECT,
    "pillar": AgentType.STATIC_OBJECT,
    "median_strip": AgentType.STATIC_OBJECT,
}


def agent_type_of(name: str) -> AgentType:
    """The core's type of a source's object type (unknown kinds are static objects)."""
    return AGENT_TYPES.get(str(name), AgentType.STATIC_OBJECT)
