"""Synth14 scenarios as nuPlan ``AbstractScenario``s over an exported GeoPackage map, and their scenario builder.

With these, nuPlan's own ``run_simulation`` (its observations, LQR controller, IDM agents for R-CLS, metrics and
aggregators) runs the Synth14 suite without the nuPlan dataset. One scenario is one Synth14 ``(type, seed)``: its
log (expert ego, agents, traffic lights at 0.1 s, 3 s of past, 15 s of simulation and 8 s after) is served through
the ``AbstractScenario`` interface, and its map through the devkit's real ``NuPlanMap`` (:mod:`.gpkg`).

Iteration 0 is the Synth14 start step; there are ``duration_steps`` iterations (150: 0 .. 14.9 s, as a 15 s nuPlan
scenario at 0.1 s has; nuPlan's open-loop metrics assume a multiple of 10). Tokens are
``<type>_<seed>``; the log name is ``synth14_<type>``; the map name is the token: every scenario's map is one map
of a shared maps root (:func:`.gpkg.write_map`), so that nuPlan's submission server, which is given only the map
name, finds it under ``$NUPLAN_DATA_ROOT/maps`` as the simulation does.
"""

from __future__ import annotations

import os
from functools import cached_property
from typing import Generator, List, Optional, Set, Type

import numpy as np

from nuplan_te_planner.devkit import require_devkit

require_devkit()

from nuplan.common.actor_state.agent import Agent  # noqa: E402
from nuplan.common.actor_state.ego_state import EgoState  # noqa: E402
from nuplan.common.actor_state.oriented_box import OrientedBox  # noqa: E402
from nuplan.common.actor_state.scene_object import SceneObjectMetadata  # noqa: E402
from nuplan.common.actor_state.state_representation import StateSE2, StateVector2D, TimePoint  # noqa: E402
from nuplan.common.actor_state.static_object import StaticObject  # noqa: E402
from nuplan.common.actor_state.tracked_objects import TrackedObjects  # noqa: E402
from nuplan.common.actor_state.tracked_objects_types import TrackedObjectType  # noqa: E402
from nuplan.common.actor_state.vehicle_parameters import VehicleParameters, get_pacifica_parameters  # noqa: E402
from nuplan.common.maps.abstract_map import AbstractMap  # noqa: E402
from nuplan.common.maps.abstract_map_factory import AbstractMapFactory  # noqa: E402
from nuplan.common.maps.maps_datatypes import (  # noqa: E402
    TrafficLightStatusData,
    TrafficLightStatuses,
    TrafficLightStatusType,
    Transform,
)
from nuplan.common.maps.nuplan_map.map_factory import get_maps_db  # noqa: E402
from nuplan.planning.scenario_builder.abstract_scenario import AbstractScenario  # noqa: E402
from nuplan.planning.scenario_builder.abstract_scenario_builder import AbstractScenarioBuilder  # noqa: E402
from nuplan.planning.scenario_builder.scenario_filter import ScenarioFilter  # noqa: E402
from nuplan.planning.scenario_builder.scenario_utils import sample_indices_with_time_horizon  # noqa: E402
from nuplan.planning.simulation.observation.observation_type import DetectionsTracks, SensorChannel, Sensors  # noqa: E402
from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling  # noqa: E402
from nuplan.planning.utils.multithreading.worker_pool import WorkerPool  # noqa: E402

from nuplan_te_planner.devkit.gpkg import MAP_VERSION, MapExport, write_map  # noqa: E402
from nuplan_te_planner.scenarios.families import FAMILIES, generate  # noqa: E402
from nuplan_te_planner.scenarios.scenario import DT_S, Scenario  # noqa: E402
from nuplan_te_planner.scene import AgentType  # noqa: E402

#: Synth14 agent type -> nuPlan tracked-object type.
TRACKED_TYPE_OF = {
    int(AgentType.VEHICLE): TrackedObjectType.VEHICLE,
    int(AgentType.PEDESTRIAN): TrackedObjectType.PEDESTRIAN,
    int(AgentType.BICYCLE): TrackedObjectType.BICYCLE,
    int(AgentType.STATIC_OBJECT): TrackedObjectType.GENERIC_OBJECT,
}
_AGENT_HEIGHT_M = 1.5


def _num_samples(num_samples: Optional[int], time_horizon: float) -> int:
    return num_samples if num_samples else int(round(time_horizon / DT_S))


class Synth14Scenario(AbstractScenario):
    """One Synth14 scenario behind nuPlan's scenario interface.

    :param scenario: the Synth14 scenario. :param export: its map as written by :func:`.gpkg.write_map`.
    :param vehicle_parameters: the ego's geometry (nuPlan's Pacifica by default).
    """

    def __init__(
        self, scenario: Scenario, export: MapExport, vehicle_parameters: Optional[VehicleParameters] = None
    ) -> None:
        self._scenario = scenario
        self._export = export
        self._vehicle = vehicle_parameters or get_pacifica_parameters()
        self._route = export.route(list(scenario.route_roadblock_ids))

    # ------------------------------------------------------------------------------------------ identity
    @property
    def synth14(self) -> Scenario:
        """The Synth14 scenario behind this one."""
        return self._scenario

    @property
    def map_export(self) -> MapExport:
        return self._export

    @property
    def token(self) -> str:
        return self._scenario.token

    @property
    def log_name(self) -> str:
        return f"synth14_{self._scenario.scenario_type}"

    @property
    def scenario_name(self) -> str:
        return self._scenario.token

    @property
    def ego_vehicle_parameters(self) -> VehicleParameters:
        return self._vehicle

    @property
    def scenario_type(self) -> str:
        return self._scenario.scenario_type

    @cached_property
    def map_api(self) -> AbstractMap:
        from nuplan.common.maps.nuplan_map.nuplan_map import NuPlanMap

        export = self._export
        return NuPlanMap(maps_db(export.maps_root, export.map_version, export.location), export.location)

    def __reduce__(self):
        return self.__class__, (self._scenario, self._export, self._vehicle)

    @property
    def database_interval(self) -> float:
        return DT_S

    def get_number_of_iterations(self) -> int:
        return self._scenario.duration_steps

    # ------------------------------------------------------------------------------------------ time
    def _step(self, iteration: int) -> int:
        step = self._scenario.start_step + int(iteration)
        if not 0 <= step < len(self._scenario.time_s):
            raise IndexError(f"iteration {iteration} is outside the log of {self.token}")
        return step

    def _time_us(self, step: int) -> int:
        return int(round(float(self._scenario.time_s[step]) * 1e6))

    def get_time_point(self, iteration: int) -> TimePoint:
        return TimePoint(self._time_us(self._step(iteration)))

    def get_lidar_to_ego_transform(self) -> Transform:
        return np.eye(4)

    # ------------------------------------------------------------------------------------------ ego
    def _ego_state(self, step: int) -> EgoState:
        ego = self._scenario.ego
        x, y, heading = ego.pose[step]
        return EgoState.build_from_rear_axle(
            rear_axle_pose=StateSE2(float(x), float(y), float(heading)),
            rear_axle_velocity_2d=StateVector2D(*map(float, ego.velocity_body[step])),
            rear_axle_acceleration_2d=StateVector2D(*map(float, ego.acceleration_body[step])),
            tire_steering_angle=float(ego.steering_angle[step]),
            time_point=TimePoint(self._time_us(step)),
            vehicle_parameters=self._vehicle,
        )

    def get_ego_state_at_iteration(self, iteration: int) -> EgoState:
        return self._ego_state(self._step(iteration))

    def get_mission_goal(self) -> Optional[StateSE2]:
        x, y, heading = self._scenario.ego.pose[-1]
        return StateSE2(float(x), float(y), float(heading))

    def get_route_roadblock_ids(self) -> List[str]:
        return list(self._route)

    def get_expert_goal_state(self) -> StateSE2:
        x, y, heading = self._scenario.ego.pose[self._step(self.get_number_of_iterations() - 1)]
        return StateSE2(float(x), float(y), float(heading))

    def _future_steps(self, iteration: int, time_horizon: float, num_samples: Optional[int]) -> List[int]:
        indices = sample_indices_with_time_horizon(_num_samples(num_samples, time_horizon), time_horizon, DT_S)
        step = self._step(iteration)
        # as nuPlan's database query: a log that ends sooner gives the samples it has (Synth14 logs run 8 s on)
        return [step + i for i in indices if step + i < len(self._scenario.time_s)]

    def _past_steps(self, iteration: int, time_horizon: float, num_samples: Optional[int]) -> List[int]:
        indices = sample_indices_with_time_horizon(_num_samples(num_samples, time_horizon), time_horizon, DT_S)
        step = self._step(iteration)
        if step - indices[-1] < 0:
            raise ValueError(f"{time_horizon} s of past is more than the log of {self.token} holds")
        return [step - i for i in reversed(indices)]

    def get_ego_future_trajectory(
        self, iteration: int, time_horizon: float, num_samples: Optional[int] = None
    ) -> Generator[EgoState, None, None]:
        for step in self._future_steps(iteration, time_horizon, num_samples):
            yield self._ego_state(step)

    def get_ego_past_trajectory(
        self, iteration: int, time_horizon: float, num_samples: Optional[int] = None
    ) -> Generator[EgoState, None, None]:
        for step in self._past_steps(iteration, time_horizon, num_samples):
            yield self._ego_state(step)

    def get_future_timestamps(
        self, iteration: int, time_horizon: float, num_samples: Optional[int] = None
    ) -> Generator[TimePoint, None, None]:
        for step in self._future_steps(iteration, time_horizon, num_samples):
            yield TimePoint(self._time_us(step))

    def get_past_timestamps(
        self, iteration: int, time_horizon: float, num_samples: Optional[int] = None
    ) -> Generator[TimePoint, None, None]:
        for step in self._past_steps(iteration, time_horizon, num_samples):
            yield TimePoint(self._time_us(step))

    # ------------------------------------------------------------------------------------------ agents
    def _objects(self, step: int, filter_track_tokens: Optional[Set[str]] = None) -> List[object]:
        agents = self._scenario.agents
        present = np.flatnonzero(agents.observed[step])
        timestamp = self._time_us(step)
        out = []
        for k in present:  # building devkit objects is inherently per object
            token = agents.track_tokens[k]
            if filter_track_tokens is not None and token not in filter_track_tokens:
                continue
            x, y, heading = agents.pose[step, k]
            length, width = agents.size[step, k]
            box = OrientedBox(
                StateSE2(float(x), float(y), float(heading)), float(length), float(width), _AGENT_HEIGHT_M
            )
            metadata = SceneObjectMetadata(timestamp, f"{token}_{step}", int(k), token)
            kind = TRACKED_TYPE_OF[int(agents.agent_type[k])]
            if kind == TrackedObjectType.GENERIC_OBJECT:
                out.append(StaticObject(kind, box, metadata))
            else:
                velocity = StateVector2D(*map(float, agents.velocity[step, k]))
                out.append(Agent(kind, box, velocity, metadata))
        return out

    def get_tracked_objects_at_iteration(
        self, iteration: int, future_trajectory_sampling: Optional[TrajectorySampling] = None
    ) -> DetectionsTracks:
        return DetectionsTracks(TrackedObjects(self._objects(self._step(iteration))))

    def get_tracked_objects_within_time_window_at_iteration(
        self,
        iteration: int,
        past_time_horizon: float,
        future_time_horizon: float,
        filter_track_tokens: Optional[Set[str]] = None,
        future_trajectory_sampling: Optional[TrajectorySampling] = None,
    ) -> DetectionsTracks:
        step = self._step(iteration)
        lo = max(0, step - int(round(past_time_horizon / DT_S)))
        hi = min(len(self._scenario.time_s) - 1, step + int(round(future_time_horizon / DT_S)))
        objects = [o for s in range(lo, hi + 1) for o in self._objects(s, filter_track_tokens)]
        return DetectionsTracks(TrackedObjects(objects))

    def get_past_tracked_objects(
        self,
        iteration: int,
        time_horizon: float,
        num_samples: Optional[int] = None,
        future_trajectory_sampling: Optional[TrajectorySampling] = None,
    ) -> Generator[DetectionsTracks, None, None]:
        for step in self._past_steps(iteration, time_horizon, num_samples):
            yield DetectionsTracks(TrackedObjects(self._objects(step)))

    def get_future_tracked_objects(
        self,
        iteration: int,
        time_horizon: float,
        num_samples: Optional[int] = None,
        future_trajectory_sampling: Optional[TrajectorySampling] = None,
    ) -> Generator[DetectionsTracks, None, None]:
        for step in self._future_steps(iteration, time_horizon, num_samples):
            yield DetectionsTracks(TrackedObjects(self._objects(step)))

    # ------------------------------------------------------------------------------------------ sensors
    def get_sensors_at_iteration(self, iteration: int, channels: Optional[List[SensorChannel]] = None) -> Sensors:
        return Sensors(pointcloud=None, images=None)

    def get_past_sensors(
        self,
        iteration: int,
        time_horizon: float,
        num_samples: Optional[int] = None,
        channels: Optional[List[SensorChannel]] = None,
    ) -> Generator[Sensors, None, None]:
        for _ in self._past_steps(iteration, time_horizon, num_samples):
            yield Sensors(pointcloud=None, images=None)

    # ------------------------------------------------------------------------------------------ traffic lights
    def _lights(self, step: int) -> List[TrafficLightStatusData]:
        timestamp = self._time_us(step)
        return [
            TrafficLightStatusData(TrafficLightStatusType(int(state)), self._export.lane_fid[lane], timestamp)
            for lane, state in self._scenario.light_states(step).items()
        ]

    def get_traffic_light_status_at_iteration(self, iteration: int) -> Generator[TrafficLightStatusData, None, None]:
        yield from self._lights(self._step(iteration))

    def get_past_traffic_light_status_history(
        self, iteration: int, time_horizon: float, num_samples: Optional[int] = None
    ) -> Generator[TrafficLightStatuses, None, None]:
        for step in self._past_steps(iteration, time_horizon, num_samples):
            yield TrafficLightStatuses(self._lights(step))

    def get_future_traffic_light_status_history(
        self, iteration: int, time_horizon: float, num_samples: Optional[int] = None
    ) -> Generator[TrafficLightStatuses, None, None]:
        for step in self._future_steps(iteration, time_horizon, num_samples):
            yield TrafficLightStatuses(self._lights(step))


def maps_db(maps_root: str, map_version: str, map_name: str):
    """The devkit's (cached) ``GPKGMapsDB`` of ``maps_root``, opened again when it was opened before ``map_name``
    was written there (it reads the root's version json once, when it opens)."""
    db = get_maps_db(maps_root, map_version)
    if map_name not in db.get_locations():
        get_maps_db.cache_clear()
        db = get_maps_db(maps_root, map_version)
    return db


def build_scenario(scenario_type: str, seed: int, maps_root: str, vehicle_parameters=None) -> Synth14Scenario:
    """Generate one Synth14 scenario and export its map, named by its token, to ``maps_root``."""
    scenario = generate(scenario_type, seed)
    export = write_map(scenario.map, maps_root, map_name=scenario.token)
    return Synth14Scenario(scenario, export, vehicle_parameters)


class Synth14ScenarioBuilder(AbstractScenarioBuilder):
    """nuPlan scenario builder over Synth14 (``scenario_builder=synth14``).

    nuPlan's run_simulation refuses it unless ``NUPLAN_SIMULATION_ALLOW_ANY_BUILDER=1`` is set.

    The scenario filter's ``scenario_types`` (None: all 14), ``num_scenarios_per_type`` (seeds ``first_seed ..``;
    None: 1), ``scenario_tokens`` (``(log_name, "<type>_<seed>")`` pairs; they replace the two above) and
    ``limit_total_scenarios`` are honoured; the other fields concern real logs and are ignored.

    :param maps_root: the maps root the GeoPackages are written to (one map per scenario, named by its token).
    :param first_seed: seed of the first scenario of each type.
    :param vehicle_parameters: the ego's geometry (nuPlan's scenario builders all take it).
    """

    def __init__(self, maps_root: str, first_seed: int = 0, vehicle_parameters: Optional[VehicleParameters] = None):
        self._maps_root = os.path.abspath(os.path.expanduser(str(maps_root)))
        self._first_seed = int(first_seed)
        self._vehicle = vehicle_parameters or get_pacifica_parameters()

    @classmethod
    def get_scenario_type(cls) -> Type[AbstractScenario]:
        return Synth14Scenario

    def _requested(self, scenario_filter: ScenarioFilter) -> List[tuple]:
        if scenario_filter.scenario_tokens:
            pairs = []
            for entry in scenario_filter.scenario_tokens:
                token = entry[-1] if not isinstance(entry, str) else entry
                scenario_type, _, seed = str(token).rpartition("_")
                if scenario_type not in FAMILIES or not seed.isdigit():
                    raise ValueError(f"{token!r} is not a Synth14 token '<type>_<seed>'")
                pairs.append((scenario_type, int(seed)))
            return pairs
        types = list(scenario_filter.scenario_types or sorted(FAMILIES))
        unknown = sorted(set(types) - set(FAMILIES))
        if unknown:
            raise ValueError(f"unknown Synth14 scenario types {unknown}; known: {sorted(FAMILIES)}")
        per_type = scenario_filter.num_scenarios_per_type or 1
        return [(t, self._first_seed + k) for t in types for k in range(per_type)]

    def get_scenarios(self, scenario_filter: ScenarioFilter, worker: WorkerPool) -> List[AbstractScenario]:
        pairs = self._requested(scenario_filter)
        limit = scenario_filter.limit_total_scenarios
        if limit is not None:
            count = int(limit * len(pairs)) if isinstance(limit, float) and limit <= 1.0 else int(limit)
            pairs = pairs[: max(count, 0)]
        return [build_scenario(t, seed, self._maps_root, self._vehicle) for t, seed in pairs]

    def get_map_factory(self) -> AbstractMapFactory:
        """nuPlan's map factory over the maps root: a scenario's map by its name (the scenario's token), for the
        scenarios that this builder has served (nuBoard asks for it)."""
        from nuplan.common.maps.nuplan_map.map_factory import NuPlanMapFactory

        return NuPlanMapFactory(get_maps_db(self._maps_root, MAP_VERSION))


def nuplan_safe_name(token: str) -> str:
    """A recorded-log token (``<source>/<file>/<ego>/<start>``) as nuPlan names scenarios and logs in file paths."""
    return token.replace("/", "__")


class RecordedLogScenario(Synth14Scenario):
    """A recorded-log scenario (:mod:`nuplan_te_planner.reallogs`) behind nuPlan's interface: the Synth14 scenario
    class over the log's window, named for nuPlan's output paths (``/`` -> ``__``); ``log_name`` is the log file."""

    @property
    def token(self) -> str:
        return nuplan_safe_name(self._scenario.token)

    @property
    def log_name(self) -> str:
        return nuplan_safe_name("/".join(self._scenario.token.split("/")[:2]))

    @property
    def scenario_name(self) -> str:
        return self.token


class RealLogScenarioBuilder(AbstractScenarioBuilder):
    """nuPlan scenario builder over recorded logs (``scenario_builder=reallogs``): ScenarioNet descriptions and
    CommonRoad files under ``data_root`` (folders searched recursively; several roots separated by commas or given
    as a list), cut into windows as ``te-planner simulate --suite reallogs`` cuts them, each log's map exported to a
    GeoPackage under ``maps_root``.

    The scenario filter's ``scenario_types`` (sources: ``nuscenes``, ``waymo``, ``ngsim``, ...), ``log_names``
    (``<source>__<file stem>``), ``scenario_tokens`` (``<source>__<file>__<ego>__<start>``) and
    ``limit_total_scenarios`` are honoured.

    :param egos_per_log: scenarios per log file (:class:`~nuplan_te_planner.reallogs.WindowConfig`).
    :param min_future_s: the expert's log after the last iteration that a window must have: 0.5 s for the
        closed-loop challenges (nuPlan's log replay reads 0.5 s ahead), 8 s for ``open_loop_boxes`` (its metrics
        compare 8 s after the last sampled frame; ``te-planner nuplan`` sets it). A window of a log that ends
        sooner is cut shorter or not at all.
    """

    def __init__(
        self,
        data_root,
        maps_root: str,
        egos_per_log: int = 1,
        min_future_s: float = 0.5,
        vehicle_parameters: Optional[VehicleParameters] = None,
    ) -> None:
        roots = data_root if isinstance(data_root, (list, tuple)) else str(data_root).split(",")
        self._roots = [os.path.abspath(os.path.expanduser(str(r).strip())) for r in roots if str(r).strip()]
        if not self._roots:
            raise ValueError("scenario_builder.data_root names no folder of recorded logs")
        self._maps_root = os.path.abspath(os.path.expanduser(str(maps_root)))
        self._egos_per_log = int(egos_per_log)
        self._min_future_steps = max(int(round(float(min_future_s) / DT_S)), 1)
        self._vehicle = vehicle_parameters or get_pacifica_parameters()

    @classmethod
    def get_scenario_type(cls) -> Type[AbstractScenario]:
        return RecordedLogScenario

    def get_scenarios(self, scenario_filter: ScenarioFilter, worker: WorkerPool) -> List[AbstractScenario]:
        import dataclasses
        import logging

        from nuplan_te_planner.reallogs import WindowConfig, load_suite, log_scenarios

        window = WindowConfig(egos_per_log=self._egos_per_log)
        if self._min_future_steps > window.min_future_steps:
            window = dataclasses.replace(window, min_future_steps=self._min_future_steps)
        entries, skipped = load_suite(self._roots, window)
        for skip in skipped:
            logging.getLogger(__name__).warning("recorded log skipped: %s: %s", skip.path, skip.reason)
        tokens = {str(t[-1] if not isinstance(t, str) else t) for t in scenario_filter.scenario_tokens or ()}
        types = set(scenario_filter.scenario_types or ())
        logs = set(scenario_filter.log_names or ())
        chosen = []
        for path, index, token in entries:
            name = nuplan_safe_name(token)
            if tokens and name not in tokens and token not in tokens:
                continue
            if types and token.split("/")[0] not in types:
                continue
            if logs and nuplan_safe_name("/".join(token.split("/")[:2])) not in logs:
                continue
            chosen.append((path, index))
        limit = scenario_filter.limit_total_scenarios
        if limit is not None:
            count = int(limit * len(chosen)) if isinstance(limit, float) and limit <= 1.0 else int(limit)
            chosen = chosen[: max(count, 0)]
        exports: dict = {}
        out = []
        for path, index in chosen:
            scenario = log_scenarios(path, window)[0][index]
            if path not in exports:
                map_name = nuplan_safe_name("/".join(scenario.token.split("/")[:2]))
                exports[path] = write_map(scenario.map, self._maps_root, map_name=map_name, keep_lane_polygons=True)
            out.append(RecordedLogScenario(scenario, exports[path], self._vehicle))
        return out

    def get_map_factory(self) -> AbstractMapFactory:
        """nuPlan's map factory over the maps root: a log's map by its name (the scenario's ``log_name``)."""
        from nuplan.common.maps.nuplan_map.map_factory import NuPlanMapFactory

        return NuPlanMapFactory(get_maps_db(self._maps_root, MAP_VERSION))
