"""Planners the runner can drive, behind one small interface: the TE planner and two baselines."""

from __future__ import annotations

import abc
import logging
from typing import Optional

import numpy as np

from nuplan_te_planner.planner import PlannedTrajectory, PlannerConfig, TEPlanner
from nuplan_te_planner.scenarios.scenario import Scenario
from nuplan_te_planner.scene import Scene
from nuplan_te_planner.scoring import (
    MapConfig,
    ProposalConfig,
    ScoringMap,
    centerline_proposals,
    constant_velocity_forecasts,
)

logger = logging.getLogger(__name__)

HORIZON_STEPS = 80
DT_S = 0.1


class RunnerPlanner(abc.ABC):
    """What the runner needs of a planner: a name, a per-scenario reset and one planning step."""

    name = "planner"

    def initialize(self, scenario: Scenario) -> None:  # noqa: B027 - optional hook, a no-op by default
        """Called before each scenario (the scenario is given for log replay only; real planners ignore it)."""

    @abc.abstractmethod
    def plan(self, scene: Scene, step: int) -> PlannedTrajectory:
        """The ego trajectory (8 s at 0.1 s from the scene's time, rear axle, global) at log ``step``."""


class ExpertReplay(RunnerPlanner):
    """Returns the expert's logged future (8 s; past the log's end it continues at the last logged speed)."""

    name = "expert_replay"

    def __init__(self) -> None:
        self._scenario: Optional[Scenario] = None

    def initialize(self, scenario: Scenario) -> None:
        self._scenario = scenario

    def plan(self, scene: Scene, step: int) -> PlannedTrajectory:
        if self._scenario is None:
            raise RuntimeError("ExpertReplay.initialize(scenario) must be called first")
        log = self._scenario.ego
        end = len(log.pose) - 1
        index = np.arange(step, step + HORIZON_STEPS + 1)
        pose = log.pose[np.minimum(index, end)].copy()
        beyond = np.maximum(index - end, 0) * DT_S
        speed_end = log.velocity_body[end, 0]
        heading_end = log.pose[end, 2]
        pose[:, 0] += beyond * speed_end * np.cos(heading_end)
        pose[:, 1] += beyond * speed_end * np.sin(heading_end)
        time_s = scene.time_s + np.arange(HORIZON_STEPS + 1) * DT_S
        return PlannedTrajectory.from_poses(time_s, pose, float(log.velocity_body[step, 0]))


class IDMFollower(RunnerPlanner):
    """Follows the route's centre line at the speed limit with the IDM behind agents moving at constant velocity (the
    centre-line proposal of the TE planner with offset 0 and 100% of the limit, without any scoring)."""

    name = "idm_follower"

    def __init__(self, map_config: Optional[MapConfig] = None) -> None:
        self.map_config = map_config or MapConfig()
        self.proposals = ProposalConfig(
            lateral_offsets_m=(0.0,),
            speed_fractions=(1.0,),
            stop_deceleration_mps2=None,
            max_lateral_acceleration_mps2=None,
        )

    def plan(self, scene: Scene, step: int) -> PlannedTrajectory:
        scoring_map = ScoringMap(scene, self.map_config)
        forecasts = constant_velocity_forecasts(scene, 1, DT_S)
        poses = centerline_proposals(scene, scoring_map, forecasts, HORIZON_STEPS, DT_S, self.proposals)
        time_s = scene.time_s + np.arange(HORIZON_STEPS + 1) * DT_S
        speed0 = float(scene.ego.velocity_body[-1, 0])
        if poses is None:  # no route lane near the ego: stand still
            logger.warning("idm_follower: no route path near the ego; stopping")
            pose = np.repeat(scene.ego.current_pose[None], HORIZON_STEPS + 1, axis=0)
            return PlannedTrajectory.from_poses(time_s, pose, speed0)
        return PlannedTrajectory.from_poses(time_s, poses[0], speed0)


class TEPlannerAdapter(RunnerPlanner):
    """The TE planner (GameFormer + TE gate + PDM-style scorer)."""

    name = "te_planner"

    def __init__(self, planner: TEPlanner) -> None:
        self.planner = planner
        self.last_report = None

    @classmethod
    def build(cls, checkpoint: Optional[str] = None, config: Optional[PlannerConfig] = None, seed: int = 0):
        """From a checkpoint (default: ``$TE_GAMEFORMER_CHECKPOINT``, else the shipped one); ``"random"``: a
        GameFormer with random weights from ``seed``, logged as such."""
        import torch

        torch.manual_seed(seed)  # only random weights draw from it
        return cls(TEPlanner(checkpoint_path=checkpoint, config=config or PlannerConfig()))

    def initialize(self, scenario: Scenario) -> None:
        self.last_report = None  # no lane change under way at a scenario's start

    def plan(self, scene: Scene, step: int) -> PlannedTrajectory:
        committed = None if self.last_report is None else self.last_report.lane_change_lane_id
        result = self.planner.plan(scene, committed)
        self.last_report = result.report
        return result.trajectory


PLANNERS = ("te_planner", "expert_replay", "idm_follower")
