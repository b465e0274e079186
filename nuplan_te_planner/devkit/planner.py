"""``TEGameFormerPlanner``: the TE planner as a nuPlan ``AbstractPlanner`` (``planner=te_gameformer``).

Each ``compute_planner_trajectory`` call turns the ``PlannerInput`` into a :class:`~nuplan_te_planner.scene.Scene`
(:class:`~.scene_builder.SceneBuilder`), runs :class:`~nuplan_te_planner.planner.TEPlanner` (features, gated
GameFormer, scored candidates, safety fallbacks) and returns an ``InterpolatedTrajectory`` of rear-axle ``EgoState``s
in the global frame that starts at the current time and lasts ``trajectory_horizon_s`` (8 s, nuPlan's rule).

Failures never stop the simulation: a scene that cannot be built (odd map data, an observation of the wrong type)
is logged with its traceback and answered with a straight stopping trajectory; the core planner already logs model
failures and falls back to stopping. Only a non-finite ego state (which nuPlan never produces) raises.

The model is loaded in :meth:`initialize`, not in the constructor, so that the planner object nuPlan's workers pickle
stays small (GameFormer-Planner does the same).
"""

from __future__ import annotations

import logging
import math
import os
import threading
from dataclasses import replace
from typing import List, Optional, Sequence, Type

import numpy as np

from nuplan_te_planner.devkit import require_devkit

require_devkit()

import torch  # noqa: E402
from nuplan.common.actor_state.ego_state import EgoState  # noqa: E402
from nuplan.common.actor_state.state_representation import StateSE2, StateVector2D, TimePoint  # noqa: E402
from nuplan.common.actor_state.vehicle_parameters import get_pacifica_parameters  # noqa: E402
from nuplan.planning.simulation.observation.observation_type import DetectionsTracks, Observation  # noqa: E402
from nuplan.planning.simulation.planner.abstract_planner import (  # noqa: E402
    AbstractPlanner,
    PlannerInitialization,
    PlannerInput,
)
from nuplan.planning.simulation.trajectory.abstract_trajectory import AbstractTrajectory  # noqa: E402
from nuplan.planning.simulation.trajectory.interpolated_trajectory import InterpolatedTrajectory  # noqa: E402

from nuplan_te_planner.control import VehicleParameters  # noqa: E402
from nuplan_te_planner.devkit.route_graph import repair_nuplan_route  # noqa: E402
from nuplan_te_planner.devkit.scene_builder import SceneBuilder  # noqa: E402
from nuplan_te_planner.model.checkpoint import SHIPPED_CHECKPOINT, resolve_checkpoint  # noqa: E402
from nuplan_te_planner.planner import PlannedTrajectory, PlannerConfig, PlanReport, TEPlanner, straight_stop  # noqa: E402
from nuplan_te_planner.route import RouteRepair  # noqa: E402
from nuplan_te_planner.scoring.crossings import CrossingConfig  # noqa: E402
from nuplan_te_planner.scoring.pulling_away import JunctionEntryConfig, PullingAwayConfig  # noqa: E402
from nuplan_te_planner.step_process import (  # noqa: E402
    STEP_PROCESS_MODES,
    PlannerSpec,
    StepProcess,
    StepProcessDied,
    thread_step_process,
)

logger = logging.getLogger(__name__)


def vehicle_from_devkit(parameters: object) -> VehicleParameters:
    """nuPlan's ``VehicleParameters`` -> the core's."""
    return VehicleParameters(
        width_m=float(parameters.width),
        front_length_m=float(parameters.front_length),
        rear_length_m=float(parameters.rear_length),
        wheel_base_m=float(parameters.wheel_base),
        cog_position_from_rear_axle_m=float(parameters.cog_position_from_rear_axle),
        height_m=float(parameters.height) if parameters.height is not None else VehicleParameters().height_m,
    )


def to_ego_states(
    trajectory: PlannedTrajectory, start: TimePoint, vehicle_parameters: object, float32_states: bool = False
) -> List[EgoState]:
    """Rear-axle ``EgoState``s of a planned trajectory; times are ``start`` + offsets (exact microseconds).

    Steering is the kinematic-bicycle angle of the path curvature ``yaw_rate / speed`` (0 below 0.1 m/s).
    ``float32_states``: every pose, velocity, acceleration, steering angle and yaw rate rounded to the nearest
    float32, the precision of the leaderboard's protobuf messages (``StateSE2``, ``StateVector2D`` and ``EgoState``
    hold 32-bit floats), so that ``RemotePlanner`` reads back exactly the states the planner returned.
    """
    offsets_us = np.round((trajectory.time_s - trajectory.time_s[0]) * 1e6).astype(np.int64)
    speed = trajectory.speed_mps
    curvature = np.where(np.abs(speed) > 0.1, trajectory.yaw_rate_rps / np.maximum(np.abs(speed), 0.1), 0.0)
    steering = np.arctan(vehicle_parameters.wheel_base * curvature)
    pose, acceleration, yaw_rate = trajectory.pose, trajectory.acceleration_mps2, trajectory.yaw_rate_rps
    if float32_states:
        pose, speed, acceleration, steering, yaw_rate = (
            np.asarray(values, dtype=np.float64).astype(np.float32).astype(np.float64)
            for values in (pose, speed, acceleration, steering, yaw_rate)
        )
    return [
        EgoState.build_from_rear_axle(
            rear_axle_pose=StateSE2(float(x), float(y), float(h)),
            rear_axle_velocity_2d=StateVector2D(float(v), 0.0),
            rear_axle_acceleration_2d=StateVector2D(float(a), 0.0),
            tire_steering_angle=float(d),
            time_point=TimePoint(int(start.time_us + dt)),
            vehicle_parameters=vehicle_parameters,
            angular_vel=float(w),
        )
        for (x, y, h), v, a, d, w, dt in zip(pose, speed, acceleration, steering, yaw_rate, offsets_us)
    ]


def _pulling_away(
    base: Optional[PullingAwayConfig], pulling_away: bool, junction_entry: bool
) -> Optional[PullingAwayConfig]:
    """The planner's pulling-away hypotheses from the two keywords (the base config's settings where it has them)."""
    if not pulling_away:
        return None
    config = base or PullingAwayConfig()
    return replace(config, junction_entry=(config.junction_entry or JunctionEntryConfig()) if junction_entry else None)


class TEGameFormerPlanner(AbstractPlanner):
    """GameFormer + Trajectory Entropy gate + PDM-style scorer, for nuPlan's closed- and open-loop simulations.

    :param checkpoint_path: a GameFormer-Planner state dict. None: ``$TE_GAMEFORMER_CHECKPOINT``, else the shipped
        Synth14 checkpoint (logged: not a nuPlan model); ``"random"``: random weights (logged; smoke runs only).
    :param thresholds: TE gate thresholds ``[T^0, T^1]`` (None: gate off). The paper's values: Test14-random
        ``[30, 28]``; Test14-hard ``[30, 25]``, and ``[40, 30]`` for R-CLS.
    :param freeze_ego: whether the gate may freeze the ego (default False: the ego's modes are the candidates).
    :param entropy_normalization: ``step`` (the paper's eq. 10), ``displacement`` or ``final`` (its ablation).
    :param candidate_sources: subset of ``ego_modes``, ``planner_plan``, ``centerline``.
    :param forecast_mode: how the scorer turns the agents' modes into forecasts.
    :param hybrid_horizon_s: PDM-Hybrid's output: the scored winner up to this time [s], the planner head's plan
        after it (None: the winner throughout; see :class:`PlannerConfig`).
    :param device: torch device; :param torch_threads: intra-op threads (None: torch's default).
    :param precision: the forward's arithmetic, ``"32"`` (float32), ``"bf16"`` or ``"auto"``
        (:attr:`PlannerConfig.precision <nuplan_te_planner.planner.PlannerConfig>`).
    :param query_radius_m: / :param drivable_radius_m: map query radii (see :class:`SceneBuilder`).
    :param repair_route: repair the scenario's route at the first planning step (:mod:`nuplan_te_planner.route`:
        prepend the roadblocks from the ego to the route, fill gaps), as PDM-Closed does; False uses it as given,
        as GameFormer-Planner does.
    :param seed: torch seed of the random weights (``checkpoint_path="random"``).
    :param planner_name: the name nuPlan files results under.
    :param config: a complete :class:`PlannerConfig` (Python use); the keyword settings override its fields.
    :param progress_on_route_only: a candidate's progress counts until its centre leaves the route's lanes
        (:class:`~nuplan_te_planner.scoring.ScorerConfig`; default False, PDM-Closed's measure).
    :param lane_changes: centre-line proposals that change into a route lane beside the ego's
        (:attr:`ProposalConfig.lane_changes <nuplan_te_planner.scoring.ProposalConfig>`; default False: PDM-Closed's
        grid, within 1 m of the route path).
    :param float32_states: return states rounded to float32 (:func:`to_ego_states`; default True), the precision in
        which the leaderboard's ``RemotePlanner`` receives them, so that a simulation drives the same trajectory
        in-process and through the submission server (about 1e-5 m at 100 m from the map's origin).
    :param step_process: where the step runs (:mod:`nuplan_te_planner.step_process`): ``auto`` (default) in a
        child process of its own when the planner is set up off the main thread (nuPlan's
        ``single_machine_thread_pool``, a gRPC server's threads), where the other threads' Python would otherwise
        hold up every torch and numpy call of the step; in-process on the main thread (``sequential``,
        ``ray_distributed``). ``always`` / ``never`` force it. Same trajectories either way.
    :param crossing_hypotheses: with hedged forecasts, a pedestrian standing at a crosswalk on the route, facing it,
        is also thought to step out (:mod:`nuplan_te_planner.scoring.crossings`; default True).
    :param pulling_away_hypotheses: with hedged forecasts, a vehicle or cyclist that is accelerating is also thought
        to keep accelerating (:mod:`nuplan_te_planner.scoring.pulling_away`; default True).
    :param junction_entry_hypotheses: with the pulling-away hypotheses, a vehicle or cyclist standing at a junction
        entry whose straight-on line crosses the route inside the junction ahead is also thought to pull away
        (:class:`~nuplan_te_planner.scoring.pulling_away.JunctionEntryConfig`; default True).
    """

    requires_scenario: bool = False

    def __init__(
        self,
        checkpoint_path: Optional[str] = None,
        thresholds: Optional[Sequence[float]] = (30.0, 28.0),
        freeze_ego: bool = False,
        entropy_normalization: str = "step",
        candidate_sources: Sequence[str] = ("ego_modes", "planner_plan", "centerline"),
        forecast_mode: str = "most_likely",
        hybrid_horizon_s: Optional[float] = None,
        device: str = "cpu",
        torch_threads: Optional[int] = None,
        precision: str = "32",
        query_radius_m: float = 60.0,
        drivable_radius_m: float = 110.0,
        repair_route: bool = True,
        seed: int = 0,
        planner_name: str = "te_gameformer",
        config: Optional[PlannerConfig] = None,
        progress_on_route_only: bool = False,
        lane_changes: bool = False,
        float32_states: bool = True,
        step_process: str = "auto",
        crossing_hypotheses: bool = True,
        pulling_away_hypotheses: bool = True,
        junction_entry_hypotheses: bool = True,
    ) -> None:
        if step_process not in STEP_PROCESS_MODES:
            raise ValueError(f"step_process must be one of {STEP_PROCESS_MODES}, got {step_process!r}")
        base = config or PlannerConfig()
        self.config = replace(
            base,
            scorer=replace(base.scorer, progress_on_route_only=bool(progress_on_route_only)),
            proposals=replace(base.proposals, lane_changes=bool(lane_changes)),
            thresholds=None if thresholds is None else tuple(float(t) for t in thresholds),
            freeze_ego=bool(freeze_ego),
            entropy_normalization=str(entropy_normalization),
            candidate_sources=tuple(candidate_sources),
            forecast_mode=str(forecast_mode),
            hybrid_horizon_s=None if hybrid_horizon_s is None else float(hybrid_horizon_s),
            device=str(device),
            precision=str(precision),
            vehicle=vehicle_from_devkit(get_pacifica_parameters()),
            crossings=(base.crossings or CrossingConfig()) if crossing_hypotheses else None,
            pulling_away=_pulling_away(base.pulling_away, pulling_away_hypotheses, junction_entry_hypotheses),
        )
        self.checkpoint_path = checkpoint_path
        self.torch_threads = torch_threads
        self.query_radius_m = float(query_radius_m)
        self.drivable_radius_m = float(drivable_radius_m)
        self.repair_route = bool(repair_route)
        self.seed = int(seed)
        self.float32_states = bool(float32_states)
        self.step_process = str(step_process)
        self._name = str(planner_name)
        self._planner: Optional[TEPlanner] = None  # the in-process step
        self._spec: Optional[PlannerSpec] = None  # the step in this thread's child process ...
        self._child: Optional[StepProcess] = None  # ... which is this one (looked up again once it died)
        self._scenes: Optional[SceneBuilder] = None
        self._route_pending = False  # the route still awaits its repair (the ego's position comes with the first input)
        self.route_repair: Optional[RouteRepair] = None  # what the repair did in this scenario
        self.last_report: Optional[PlanReport] = None

    def __getstate__(self) -> dict:
        """Without the step process (a pipe and a lock): nuPlan pickles the planner into its simulation logs, and for
        its workers; a copy looks its thread's step process up at its next step."""
        state = self.__dict__.copy()
        state["_child"] = None
        return state

    # ------------------------------------------------------------------------------------------ AbstractPlanner
    def name(self) -> str:
        return self._name

    def observation_type(self) -> Type[Observation]:
        return DetectionsTracks  # type: ignore[return-value]

    def initialize(self, initialization: PlannerInitialization) -> None:
        """Load the model (once per planner object) and set up the scene builder for this scenario's map and route."""
        in_child = self.step_process == "always" or (
            self.step_process == "auto" and threading.current_thread() is not threading.main_thread()
        )
        if in_child:
            self._spec = self._planner_spec()
            self._child = thread_step_process(self._spec)  # started or reused now: a bad checkpoint fails here
        else:
            if self.torch_threads is not None:
                torch.set_num_threads(int(self.torch_threads))
            if self._planner is None:
                self._planner = self._planner_spec().build()
            self._spec = self._child = None
        self._scenes = SceneBuilder(
            initialization.map_api,
            initialization.route_roadblock_ids,
            query_radius_m=self.query_radius_m,
            drivable_radius_m=self.drivable_radius_m,
        )
        self._route_pending = self.repair_route
        self.route_repair = None
        self.last_report = None  # no lane change under way at the scenario's start

    def compute_planner_trajectory(self, current_input: PlannerInput) -> AbstractTrajectory:
        if (self._planner is None and self._spec is None) or self._scenes is None:
            raise RuntimeError("TEGameFormerPlanner.initialize() must be called before compute_planner_trajectory()")
        ego_state, _ = current_input.history.current_state
        # the lane a lane change begun at the last step changes into; a step that ends in a fallback ends it
        committed = None if self.last_report is None else self.last_report.lane_change_lane_id
        self.last_report = None
        if self._route_pending:
            self._route_pending = False
            self._repair_route(ego_state)
        try:
            scene = self._scenes.build(
                current_input.history, current_input.traffic_light_data, current_input.iteration.index
            )
        except Exception:  # the simulation must go on: log with traceback, then stop safely
            logger.exception(
                "te_gameformer: could not build the scene at iteration %d; stopping", current_input.iteration.index
            )
            return self._stopping_trajectory(ego_state)
        if self._spec is None:
            result = self._planner.plan(scene, committed)
        else:
            if self._child is None or not self._child.alive:  # unpickled, or died at an earlier step
                self._child = thread_step_process(self._spec)
            try:
                result = self._child.plan(scene, self.config.thresholds, committed)
            except StepProcessDied:  # the simulation must go on: a fresh child serves the next step
                logger.exception(
                    "te_gameformer: the step process died at iteration %d; stopping", current_input.iteration.index
                )
                return self._stopping_trajectory(ego_state)
        self.last_report = result.report
        for reason in result.report.reasons:
            logger.debug("te_gameformer iteration %d: %s", current_input.iteration.index, reason)
        vehicle = ego_state.car_footprint.vehicle_parameters
        return InterpolatedTrajectory(
            to_ego_states(result.trajectory, ego_state.time_point, vehicle, self.float32_states)
        )

    # ------------------------------------------------------------------------------------------ helpers
    def _repair_route(self, ego_state: EgoState) -> None:
        """Repair the route once, where the ego is now; a repair that fails keeps the route as given (logged)."""
        route = self._scenes.route_roadblock_ids
        if not route:
            logger.warning("te_gameformer: the scenario has an empty route; planning without one")
            return
        try:
            self.route_repair = repair_nuplan_route(
                self._scenes.map_api, route, ego_state.rear_axle.x, ego_state.rear_axle.y
            )
        except Exception:  # odd map data must not stop the simulation: keep the given route
            logger.exception("te_gameformer: could not repair the route; using it as given")
            return
        self._scenes.set_route(self.route_repair.roadblock_ids)

    def set_thresholds(self, thresholds: Optional[Sequence[float]]) -> None:
        """Change the TE gate thresholds at run time (None: gate off)."""
        self.config = replace(self.config, thresholds=None if thresholds is None else tuple(thresholds))
        if self._planner is not None:
            self._planner.set_thresholds(self.config.thresholds)

    def _planner_spec(self) -> PlannerSpec:
        """What builds the step's planner: the checkpoint named, else ``$TE_GAMEFORMER_CHECKPOINT``, else the
        shipped Synth14 one (logged: it is not a nuPlan model); ``random``: random weights from ``seed`` (logged)."""
        path = resolve_checkpoint(self.checkpoint_path)
        if path is not None and os.path.abspath(path) == str(SHIPPED_CHECKPOINT):
            logger.warning(
                "te_gameformer: running the shipped Synth14 checkpoint (%s), trained on synthetic scenes, not on "
                "nuPlan; set planner.<name>.checkpoint_path or TE_GAMEFORMER_CHECKPOINT to a nuPlan-trained state dict",
                path,
            )
        return PlannerSpec(
            path,
            self.config,
            seed=self.seed,
            torch_threads=self.torch_threads,
            log_level=logging.getLogger("nuplan_te_planner").getEffectiveLevel(),
        )

    def _stopping_trajectory(self, ego_state: EgoState) -> AbstractTrajectory:
        rear = ego_state.rear_axle
        pose = np.array([rear.x, rear.y, rear.heading], dtype=np.float64)
        speed = float(ego_state.dynamic_car_state.rear_axle_velocity_2d.x)
        if not (np.isfinite(pose).all() and math.isfinite(speed)):
            raise ValueError(f"ego state is not finite: pose {pose}, speed {speed}")
        cfg = self.config
        steps = int(round(cfg.trajectory_horizon_s / cfg.dt_s))
        now_s = ego_state.time_point.time_s
        trajectory = straight_stop(pose, speed, now_s + np.arange(steps + 1) * cfg.dt_s, cfg.braking_deceleration_mps2)
        vehicle = ego_state.car_footprint.vehicle_parameters
        return InterpolatedTrajectory(to_ego_states(trajectory, ego_state.time_point, vehicle, self.float32_states))
