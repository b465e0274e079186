"""The devkit-free planner step: Scene -> gated GameFormer -> scored candidates -> a safe ego trajectory.

``TEPlanner.plan(scene)`` runs, in order:

1. **Sanitise**: agents with a non-finite current state are dropped (logged); non-finite past samples become
   unobserved. A non-finite ego state is the caller's mistake and raises ``ValueError``.
2. **Features + model**: GameFormer-Planner's features and the gated GameFormer (thresholds from the config).
   A model exception or non-finite output is logged; planning goes on with the candidates that do not need it.
3. **Candidates** (``candidate_sources``): ``ego_modes`` (the ego's modes of the last game level, the paper's
   choice), ``planner_plan`` (the planner head's plan), ``centerline`` (PDM-Closed-style IDM proposals along the
   route, a safety net). Each is 8 s at 0.1 s, rear axle, global frame, starting at the ego's current pose.
4. **Forecasts** for the other agents from the model's last level (``forecast_mode``).
5. **Scoring**: every candidate is tracked by nuPlan's LQR + kinematic bicycle for the scoring horizon and scored
   with nuPlan's metrics (:mod:`nuplan_te_planner.scoring`). The best total wins; ties go to the higher prior
   (planner plan 1, ego modes their probability, centre-line proposals 0).
6. **Safety**: PDM-Closed's emergency stop (the winner has an at-fault collision within ``emergency_time_s`` while
   the ego is at most ``emergency_max_speed_mps``) and a stopping fallback when no candidate scores above
   ``min_total_score`` (both logged). A trajectory that is not finite is never returned.
7. **Hybrid output** (``hybrid_horizon_s``, off by default): PDM-Hybrid's split of the returned trajectory, the
   scored winner up to the horizon and the planner head's plan after it, so that the open-loop metrics (which read
   the trajectory at 3, 5 and 8 s) see the learned plan. The closed loop still mostly drives the winner: the LQR
   tracker follows the first second, but it fits its reference speed and curvature to the whole trajectory
   (regularised least squares, as nuPlan's), so a tail far from the winner moves that fit too. Stops are never
   split.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Tuple

import numpy as np
import torch

from nuplan_te_planner.angles import wrap_angle
from nuplan_te_planner.arrays import single_threaded_blas
from nuplan_te_planner.control import (
    PACIFICA,
    BicycleConfig,
    EgoDynamicState,
    LQRConfig,
    VehicleParameters,
    simulate_tracking,
)
from nuplan_te_planner.features import FeatureBuilder, FeatureConfig
from nuplan_te_planner.model import GameFormer, GateConfig, load_gameformer
from nuplan_te_planner.model.checkpoint import (
    SHIPPED_CHECKPOINT_REALLOG_THRESHOLDS,
    SHIPPED_CHECKPOINT_THRESHOLDS,
    resolve_checkpoint,
)
from nuplan_te_planner.model.modules import FUTURE_DT_S, FUTURE_STEPS
from nuplan_te_planner.model.precision import (
    INFERENCE_PRECISIONS,
    autocast,
    autocast_weights_copy,
    inference_autocast_dtype,
)
from nuplan_te_planner.sanitize import sanitize_scene
from nuplan_te_planner.scene import Scene
from nuplan_te_planner.scoring import (
    FORECAST_MODES,
    CandidateScorer,
    CandidateScores,
    MapConfig,
    ProposalConfig,
    ScorerConfig,
    ScoringMapCache,
    centerline_proposal_rows,
    constant_velocity_forecasts,
    model_forecasts,
)
from nuplan_te_planner.scoring.crossings import CrossingConfig, with_crossing_hypotheses
from nuplan_te_planner.scoring.forecasts import headings_from_positions
from nuplan_te_planner.scoring.pulling_away import PullingAwayConfig, with_pulling_away_hypotheses
from nuplan_te_planner.scoring.scorer import METRIC_GROUPS
from nuplan_te_planner.timing import timed

logger = logging.getLogger(__name__)

CANDIDATE_SOURCES = ("ego_modes", "planner_plan", "centerline")
#: The report's source of the centre-line proposals that change lanes (``ProposalConfig.lane_changes``).
LANE_CHANGE_SOURCE = "lane_change"
DECISIONS = ("scored", "emergency_stop", "fallback_stop")
#: How the shipped Synth14 checkpoint is run best (:class:`PlannerConfig` fields; the ``te_gameformer_synth14``
#: preset, ``te-planner simulate / render --preset synth14``, ``make demo``; measured in checkpoints/MODEL_CARD.md):
#: its calibrated gate, forecasts hedged by constant velocity, the plan head and the centre-line proposals as the
#: candidates (its ego modes alone lose junction turns and lane changes), and PDM-Hybrid's output (the winner to 2 s,
#: then the plan).
SHIPPED_CHECKPOINT_OPTIONS: Dict[str, object] = {
    "thresholds": SHIPPED_CHECKPOINT_THRESHOLDS,
    "forecast_mode": "hedged",
    "candidate_sources": ("planner_plan", "centerline"),
    "hybrid_horizon_s": 2.0,
    # bfloat16 where the hardware has it: measured with this checkpoint, the step's forward in ~0.6x the time and
    # the scores of float32 (docs/results.md); another checkpoint's presets stay float32 until measured so
    "precision": "auto",
}
#: The same options with the gate calibrated on frames of recorded logs (the ``te_gameformer_reallogs`` preset,
#: ``--preset reallogs``, ``make reallogs``): a split's own thresholds, as the paper calibrates them per split.
SHIPPED_CHECKPOINT_REALLOG_OPTIONS: Dict[str, object] = {
    **SHIPPED_CHECKPOINT_OPTIONS,
    "thresholds": SHIPPED_CHECKPOINT_REALLOG_THRESHOLDS,
}
#: The keys of :attr:`PlanReport.timings_ms` [ms]: features, the gated forward, the agents' forecasts, the map
#: geometry (cached across steps), the candidates (ego modes, plan, centre-line proposals), the LQR + bicycle
#: rollouts, the metrics (and each metric group), everything after the model (``scoring``), the whole step.
PLAN_STAGES = (
    ("features", "model", "forecasts", "map", "candidates", "rollouts", "metrics")
    + METRIC_GROUPS
    + ("scoring", "total")
)
#: Candidates whose totals differ by less than this are tied (the totals are in [0, 1]; float noise is ~1e-11).
SCORE_TIE_TOLERANCE = 1e-9


#: The planner's scorer: nuPlan's metrics, with 0.55 s of margin on the 0.95 s time-to-collision bound wherever a
#: candidate keeps it (1.5 s in all; see :attr:`ScorerConfig.ttc_margin_s` and docs/design.md).
PLANNER_SCORER = ScorerConfig(ttc_margin_s=0.55, ttc_graded_when_none_keeps=True)


@dataclass(frozen=True)
class PlannerConfig:
    """Everything the planner step can be told. Defaults: the paper's Test14-random thresholds, nuPlan's metrics.

    :param thresholds: TE gate thresholds ``(T^0, ..., T^{K-1})``; None switches the gate off.
    :param freeze_ego: whether the gate may freeze the ego (see :mod:`nuplan_te_planner.model.gate`).
    :param entropy_normalization: TE normaliser used by the gate.
    :param candidate_sources: subset of :data:`CANDIDATE_SOURCES`.
    :param forecast_mode: one of :data:`nuplan_te_planner.scoring.FORECAST_MODES`.
    :param trajectory_horizon_s: length of the returned trajectory: nuPlan's rules ask for >= 8 s, GameFormer's
        candidates last 8 s.
    :param dt_s: step of the returned trajectory and of the controller.
    :param emergency_time_s: emergency stop when the winner collides at fault within this time ...
    :param emergency_max_speed_mps: ... and the ego is not faster than this.
    :param braking_deceleration_mps2: deceleration of the emergency and fallback stops (nuPlan's comfort bound).
    :param stop_for_tracker: True: the emergency stop, and a fallback stop where the best candidate collides at
        fault within ``emergency_time_s``, is a reference that the LQR tracker brakes along at
        ``braking_deceleration_mps2`` (:func:`tracked_stop`, as PDM-Closed's emergency brake). False (default): a
        braking profile at that rate, which the tracker (it follows the reference speed 1 s ahead) brakes along at
        only about 0.9 x the speed per second, 1.8 m/s^2 at 2 m/s. Off by default: on the recorded logs it wins
        one reactive run and loses one non-reactive run and a comfortable one (docs/results.md). Other fallbacks
        always use the braking profile.
    :param min_total_score: a winner at or below this total triggers the stopping fallback.
    :param hybrid_horizon_s: PDM-Hybrid's correction horizon [s]: the returned trajectory is the scored winner up to
        this time and the planner head's plan after it. None (default): the winner throughout. At least the LQR
        tracker's look-ahead (1 s), so that the reference the tracker steers towards is the winner's.
    :param device: torch device of the model.
    :param precision: the forward's arithmetic (:data:`~nuplan_te_planner.model.precision.INFERENCE_PRECISIONS`):
        ``"32"`` float32 (default; the exactness tests' and the recorded steps'), ``"bf16"`` bfloat16 autocast
        (matrix products and attention in bfloat16, norms and outputs in float32; about 0.6x the forward's time
        on a CPU with AVX512-BF16, centimetres from float32's outputs), ``"auto"`` bfloat16 where the device
        computes it natively, else float32 (:func:`~nuplan_te_planner.model.precision.has_native_bf16`).
    :param crossings: with hedged forecasts, the hypothesis that a pedestrian standing at a crosswalk on the route,
        facing it, steps out (:mod:`nuplan_te_planner.scoring.crossings`); None: no such hypothesis.
    :param pulling_away: with hedged forecasts, the hypothesis that a vehicle or cyclist that is accelerating keeps
        accelerating (:mod:`nuplan_te_planner.scoring.pulling_away`); None: no such hypothesis.
    :param scorer: the candidates' metrics: nuPlan's, with the planner's margin on the time-to-collision bound
        (:data:`PLANNER_SCORER`).
    :param comfort_from_simulation_start: put in front of each rollout, for ``ego_is_comfortable``, only the
        history the simulation drove (``Scene.iteration`` steps, at most ``scorer.comfort_history_s``): nuPlan's
        comfort metric judges the driven series from the simulation's first state, filter edge included, and never
        sees the log before it (at the first steps, a rollout that turns the logged braking into an acceleration at
        once breaks the jerk bound there). False: the last ``comfort_history_s`` of the history, log or driven.
    """

    thresholds: Optional[Tuple[float, ...]] = (30.0, 28.0)
    freeze_ego: bool = False
    entropy_normalization: str = "step"
    candidate_sources: Tuple[str, ...] = CANDIDATE_SOURCES
    forecast_mode: str = "most_likely"
    trajectory_horizon_s: float = 8.0
    dt_s: float = 0.1
    emergency_time_s: float = 2.0
    emergency_max_speed_mps: float = 5.0
    braking_deceleration_mps2: float = 4.05
    stop_for_tracker: bool = False
    min_total_score: float = 1e-6
    hybrid_horizon_s: Optional[float] = None
    device: str = "cpu"
    precision: str = "32"
    features: FeatureConfig = field(default_factory=FeatureConfig)
    scorer: ScorerConfig = field(default_factory=lambda: PLANNER_SCORER)
    proposals: ProposalConfig = field(default_factory=ProposalConfig)
    crossings: Optional[CrossingConfig] = field(default_factory=CrossingConfig)
    pulling_away: Optional[PullingAwayConfig] = field(default_factory=PullingAwayConfig)
    comfort_from_simulation_start: bool = True
    map: MapConfig = field(default_factory=MapConfig)
    lqr: LQRConfig = field(default_factory=LQRConfig)
    bicycle: BicycleConfig = field(default_factory=BicycleConfig)
    vehicle: VehicleParameters = PACIFICA

    def __post_init__(self) -> None:
        sources = tuple(self.candidate_sources)
        unknown = set(sources) - set(CANDIDATE_SOURCES)
        if unknown or not sources:
            raise ValueError(f"candidate_sources must be a non-empty subset of {CANDIDATE_SOURCES}, got {sources}")
        object.__setattr__(self, "candidate_sources", sources)
        if self.thresholds is not None:
            object.__setattr__(self, "thresholds", tuple(float(t) for t in self.thresholds))
        if self.precision not in INFERENCE_PRECISIONS:
            raise ValueError(f"precision must be one of {INFERENCE_PRECISIONS}, got {self.precision!r}")
        if self.forecast_mode not in FORECAST_MODES:
            raise ValueError(f"forecast_mode must be one of {FORECAST_MODES}, got {self.forecast_mode!r}")
        model_horizon_s = FUTURE_STEPS * FUTURE_DT_S
        if self.trajectory_horizon_s < 8.0:
            raise ValueError("nuPlan requires trajectories of at least 8 s")
        if self.trajectory_horizon_s > model_horizon_s + 1e-9:
            raise ValueError(
                f"trajectory_horizon_s cannot exceed the model's {model_horizon_s:g} s: GameFormer's modes and plan "
                f"are the candidates, got {self.trajectory_horizon_s}"
            )
        if abs(self.dt_s - self.lqr.discretization_time_s) > 1e-9:
            raise ValueError("dt_s must equal the LQR tracker's discretization time")
        if self.scorer.horizon_s > self.trajectory_horizon_s:
            raise ValueError("the scoring horizon cannot exceed the trajectory horizon")
        if self.hybrid_horizon_s is not None:
            tracked_s = self.lqr.tracking_horizon * self.lqr.discretization_time_s
            if not tracked_s <= self.hybrid_horizon_s < self.trajectory_horizon_s:
                raise ValueError(
                    f"hybrid_horizon_s must lie in [{tracked_s:g}, {self.trajectory_horizon_s:g}) s (from the LQR "
                    f"tracker's horizon to the trajectory's end), got {self.hybrid_horizon_s}"
                )

    @property
    def gate(self) -> GateConfig:
        return GateConfig(self.thresholds, freeze_ego=self.freeze_ego, normalization=self.entropy_normalization)


@dataclass(frozen=True)
class PlannedTrajectory:
    """The ego trajectory to follow: rear axle, global frame, ``time_s[0]`` = the current time.

    :param time_s: ``(N,)`` absolute time [s]. :param pose: ``(N, 3)`` x [m], y [m], heading [rad].
    :param speed_mps: ``(N,)`` longitudinal speed. :param acceleration_mps2: ``(N,)`` longitudinal acceleration.
    :param yaw_rate_rps: ``(N,)``.
    """

    time_s: np.ndarray
    pose: np.ndarray
    speed_mps: np.ndarray
    acceleration_mps2: np.ndarray
    yaw_rate_rps: np.ndarray

    @property
    def duration_s(self) -> float:
        return float(self.time_s[-1] - self.time_s[0])

    @classmethod
    def from_poses(cls, time_s: np.ndarray, pose: np.ndarray, speed0: float) -> PlannedTrajectory:
        dt = np.diff(time_s)
        step = np.diff(pose[:, :2], axis=0)
        along = np.cos(pose[:-1, 2]) * step[:, 0] + np.sin(pose[:-1, 2]) * step[:, 1]
        speed = np.concatenate([[speed0], along / dt])
        accel = np.concatenate([np.diff(speed) / dt, [0.0]])
        yaw_rate = np.concatenate([np.diff(np.unwrap(pose[:, 2])) / dt, [0.0]])
        return cls(time_s, pose, speed, accel, yaw_rate)

    def is_finite(self) -> bool:
        return all(np.isfinite(a).all() for a in (self.time_s, self.pose, self.speed_mps, self.acceleration_mps2))

    def switched_to(self, other: PlannedTrajectory, after_index: int) -> PlannedTrajectory:
        """This trajectory's samples ``0 .. after_index`` followed by ``other``'s from ``after_index + 1`` on (the same
        time axis), each sample keeping its own trajectory's speed, acceleration and yaw rate (PDM-Hybrid's split:
        the two parts need not meet)."""
        if other.time_s.shape != self.time_s.shape or not np.array_equal(other.time_s, self.time_s):
            raise ValueError("both trajectories must share one time axis")
        k = after_index + 1
        return PlannedTrajectory(
            self.time_s.copy(),
            *(
                np.concatenate([a[:k], b[k:]])
                for a, b in (
                    (self.pose, other.pose),
                    (self.speed_mps, other.speed_mps),
                    (self.acceleration_mps2, other.acceleration_mps2),
                    (self.yaw_rate_rps, other.yaw_rate_rps),
                )
            ),
        )


@dataclass
class PlanReport:
    """What happened in one planner step.

    :param decision: one of :data:`DECISIONS`. :param chosen: index of the winning candidate (-1 for a stop).
    :param candidate_sources: source of each candidate. :param candidate_prior: tie-break prior of each candidate.
    :param scores: per-candidate metric scores, None when nothing was scored.
    :param agent_tokens: tokens of the agents the model decoded (ego first, as ``"ego"``).
    :param agent_entropy: ``(levels, len(agent_tokens))`` TE of each decoded agent per game level.
    :param frozen_after_level: per decoded agent, the level whose output it kept (-1: never frozen).
    :param agent_decodes: agent-decodes the gated decoder ran.
    :param timings_ms: wall time [ms] of each stage of :data:`PLAN_STAGES` that ran (a step that scores nothing has
        no rollouts and metrics).
    :param reasons: what was logged (fallbacks, dropped agents, map gaps).
    :param candidate_poses: ``(C, 81, 3)`` the candidates (rear axle, global frame), for inspection and pictures.
    :param forecast_tokens: / :param forecast_pose: ``(A, M, T + 1, 3)`` the agents' futures the scorer used.
    :param hybrid_tail: whether the trajectory after ``hybrid_horizon_s`` is the planner head's plan.
    :param candidate_lane_ids: per candidate, the lane id a lane-change proposal changes into (``""`` otherwise).
    :param lane_change_lane_id: the lane the chosen candidate changes into (None: it changes none, or a stop):
        what the next step's ``committed_lane_id`` should be (``ProposalConfig.lane_change_commitment``).
    """

    decision: str = "fallback_stop"
    chosen: int = -1
    candidate_sources: List[str] = field(default_factory=list)
    candidate_prior: np.ndarray = field(default_factory=lambda: np.zeros(0))
    scores: Optional[CandidateScores] = None
    agent_tokens: Tuple[str, ...] = ()
    agent_entropy: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    frozen_after_level: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    agent_decodes: int = 0
    timings_ms: Dict[str, float] = field(default_factory=dict)
    reasons: List[str] = field(default_factory=list)
    candidate_poses: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 3)))
    forecast_tokens: Tuple[str, ...] = ()
    forecast_pose: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 0, 3)))
    hybrid_tail: bool = False
    candidate_lane_ids: List[str] = field(default_factory=list)
    lane_change_lane_id: Optional[str] = None


@dataclass(frozen=True)
class PlanResult:
    trajectory: PlannedTrajectory
    report: PlanReport


def _ego_state(scene: Scene, vehicle: VehicleParameters, bicycle: BicycleConfig) -> EgoDynamicState:
    ego = scene.ego
    speed = float(ego.velocity_body[-1, 0])
    yaw_rate = 0.0
    if len(ego.time_s) >= 2:
        step = float(ego.time_s[-1] - ego.time_s[-2])
        yaw_rate = float(wrap_angle(ego.pose[-1, 2] - ego.pose[-2, 2]) / step)
    if ego.steering_angle is not None and np.isfinite(ego.steering_angle[-1]):
        steering = float(ego.steering_angle[-1])
    elif abs(speed) > 0.5:
        steering = float(np.arctan(vehicle.wheel_base_m * yaw_rate / speed))
    else:
        steering = 0.0
    accel = float(ego.acceleration_body[-1, 0]) if np.isfinite(ego.acceleration_body[-1, 0]) else 0.0
    limit = bicycle.max_steering_angle_rad
    return EgoDynamicState(ego.current_pose.copy(), speed, accel, float(np.clip(steering, -limit, limit)), yaw_rate)


def _to_global(local_xy: np.ndarray, anchor: np.ndarray) -> np.ndarray:
    c, s = math.cos(anchor[2]), math.sin(anchor[2])
    x, y = local_xy[..., 0], local_xy[..., 1]
    return np.stack([anchor[0] + c * x - s * y, anchor[1] + s * x + c * y], -1)


class TEPlanner:
    """GameFormer with the TE gate, a PDM-style scorer and safety fallbacks; see the module docstring.

    The model: ``model`` when given, else the state dict ``checkpoint_path`` names
    (:func:`~nuplan_te_planner.model.checkpoint.resolve_checkpoint`: ``$TE_GAMEFORMER_CHECKPOINT``, else the
    checkpoint shipped in ``checkpoints/``; ``"random"`` for random weights, logged).
    """

    def __init__(
        self,
        model: Optional[GameFormer] = None,
        checkpoint_path: Optional[str] = None,
        config: PlannerConfig = PlannerConfig(),
    ) -> None:
        if model is None:
            # no model: the checkpoint given, else $TE_GAMEFORMER_CHECKPOINT, else the shipped one ("random": random)
            path = resolve_checkpoint(checkpoint_path)
            model = load_gameformer(path, gate=config.gate) if path else GameFormer(gate=config.gate)
        self.config = config
        self.model = model.to(config.device).eval()
        self.model.set_gate(config.gate)
        self._device = torch.device(config.device)
        self._autocast_dtype = inference_autocast_dtype(config.precision, self._device)
        # the model the step runs: this one, or its copy with the weights autocast would cast at every forward
        self._forward_model = autocast_weights_copy(self.model, self._autocast_dtype, self._device)
        self.features = FeatureBuilder(config.features)
        self.scorer = CandidateScorer(config.scorer, config.vehicle)
        # the map geometry of recent steps (consecutive steps mostly see the same map elements)
        self.scoring_maps = ScoringMapCache()

    def set_thresholds(self, thresholds: Optional[Tuple[float, ...]]) -> None:
        """Change the TE gate thresholds between steps (e.g. per scenario)."""
        self.model.set_thresholds(thresholds)
        if self._forward_model is not self.model:
            self._forward_model.set_thresholds(thresholds)

    # ------------------------------------------------------------------------------------------------ step
    def plan(self, scene: Scene, committed_lane_id: Optional[str] = None) -> PlanResult:
        """One planner step on ``scene``: the trajectory (rear axle, global frame) and the step's report.

        :param committed_lane_id: the lane a lane change begun at the last step changes into (the last report's
            ``lane_change_lane_id``; ``ProposalConfig.lane_change_commitment``); the planner keeps no state between
            steps, so the caller hands it on (None: no lane change under way, e.g. at a scenario's first step).

        numpy's BLAS runs on one thread throughout (:func:`~nuplan_te_planner.arrays.single_threaded_blas`), so that
        the step returns the same numbers in every process and at every thread count; torch keeps its threads.
        """
        if not self.config.proposals.lane_change_commitment:
            committed_lane_id = None
        with single_threaded_blas():
            return self._plan(scene, committed_lane_id)

    def _plan(self, scene: Scene, committed_lane_id: Optional[str]) -> PlanResult:
        cfg = self.config
        start = time.perf_counter()
        report = PlanReport()
        scene, messages = sanitize_scene(scene)
        for message in messages:
            self._note(report, message)
        ego_state = _ego_state(scene, cfg.vehicle, cfg.bicycle)
        steps = int(round(cfg.trajectory_horizon_s / cfg.dt_s))
        times = scene.time_s + np.arange(steps + 1) * cfg.dt_s

        t0 = time.perf_counter()
        outputs, features = self._run_model(scene, report)
        t1 = time.perf_counter()
        report.timings_ms["model"] = (t1 - t0) * 1000.0 - report.timings_ms.get("features", 0.0)

        scoring_steps = int(round(cfg.scorer.horizon_s / cfg.dt_s))
        forecast_steps = max(scoring_steps, 1)
        timings = report.timings_ms
        with timed(timings, "forecasts"):
            if outputs is not None and cfg.forecast_mode != "constant_velocity":
                level = outputs["level"]
                forecasts = model_forecasts(
                    scene,
                    features.neighbor_index,
                    level["positions"][1:],
                    level["scores"][1:],
                    cfg.forecast_mode,
                    forecast_steps,
                    cfg.dt_s,
                )
            else:
                forecasts = constant_velocity_forecasts(scene, forecast_steps, cfg.dt_s)
        with timed(timings, "map"):
            scoring_map = self.scoring_maps.get(scene, cfg.map)
        for message in scoring_map.warnings:
            self._note(report, message)
        if cfg.crossings is not None and scoring_map.route_path is not None:
            with timed(timings, "forecasts"):
                forecasts = with_crossing_hypotheses(
                    scene, forecasts, scoring_map.route_path, cfg.dt_s, cfg.crossings, cfg.vehicle
                )
        if cfg.pulling_away is not None:
            with timed(timings, "forecasts"):
                forecasts = with_pulling_away_hypotheses(
                    scene, forecasts, cfg.dt_s, cfg.pulling_away, scoring_map, cfg.vehicle
                )
        report.forecast_tokens, report.forecast_pose = forecasts.track_tokens, forecasts.pose

        with timed(timings, "candidates"):
            candidates, sources, prior, plan_pose, lane_ids = self._candidates(
                scene, outputs, forecasts, scoring_map, steps, committed_lane_id
            )
        report.candidate_lane_ids = lane_ids
        trajectory = self._choose(
            scene, ego_state, times, candidates, sources, prior, forecasts, scoring_map, report, committed_lane_id
        )
        if cfg.hybrid_horizon_s is not None and report.decision == "scored" and plan_pose is not None:
            learned = PlannedTrajectory.from_poses(times, plan_pose, ego_state.speed_mps)
            if learned.is_finite():
                trajectory = trajectory.switched_to(learned, int(round(cfg.hybrid_horizon_s / cfg.dt_s)))
                report.hybrid_tail = True
            else:
                self._note(report, "the planner head's plan is not finite; the winner is returned throughout")
        t2 = time.perf_counter()
        report.timings_ms["scoring"] = (t2 - t1) * 1000.0
        report.timings_ms["total"] = (t2 - start) * 1000.0
        return PlanResult(trajectory, report)

    def _candidates(self, scene, outputs, forecasts, scoring_map, steps: int, committed_lane_id: Optional[str]):
        """The candidate trajectories ``[(n, steps + 1, 3)]`` (rear axle, global frame) of the configured sources,
        their sources and tie-break priors, the planner head's plan ``(steps + 1, 3)`` (None without it), and per
        candidate the lane a lane change changes into (``""`` for the others)."""
        cfg = self.config
        candidates, sources, prior = [], [], []
        anchor = scene.ego.current_pose
        if outputs is not None and "ego_modes" in cfg.candidate_sources:
            xy = _to_global(outputs["level"]["positions"][0, :, :steps], anchor)
            xy = np.concatenate([np.repeat(anchor[None, None, :2], len(xy), axis=0), xy], axis=1)
            heading = headings_from_positions(xy, np.full(len(xy), anchor[2]))
            candidates.append(np.concatenate([xy, heading[..., None]], -1))
            logits = outputs["level"]["scores"][0]
            probability = np.exp(logits - logits.max())
            probability /= probability.sum()
            sources += ["ego_modes"] * len(xy)
            prior.append(probability)
        plan_pose = None
        if outputs is not None and ("planner_plan" in cfg.candidate_sources or cfg.hybrid_horizon_s is not None):
            plan = outputs["plan"][:steps]
            xy = np.concatenate([anchor[None, :2], _to_global(plan[:, :2], anchor)], 0)
            plan_pose = np.concatenate([xy, np.concatenate([[anchor[2]], plan[:, 2] + anchor[2]])[:, None]], -1)
        if plan_pose is not None and "planner_plan" in cfg.candidate_sources:
            candidates.append(plan_pose[None])
            sources.append("planner_plan")
            prior.append(np.ones(1))
        lane_ids = [""] * len(sources)
        if "centerline" in cfg.candidate_sources:
            rows = centerline_proposal_rows(
                scene,
                scoring_map,
                forecasts,
                steps,
                cfg.dt_s,
                cfg.proposals,
                cfg.vehicle,
                committed_lane_id=committed_lane_id,
            )
            if rows is not None:
                proposals, target_lane = rows
                candidates.append(proposals)
                sources += np.where(target_lane != "", LANE_CHANGE_SOURCE, "centerline").tolist()
                prior.append(np.zeros(len(proposals)))
                lane_ids += [str(lane) for lane in target_lane]
        return candidates, sources, prior, plan_pose, lane_ids

    def _note(self, report: PlanReport, message: str) -> None:
        logger.warning(message)
        report.reasons.append(message)

    def _run_model(self, scene: Scene, report: PlanReport):
        """Features and the gated forward pass; (None, features) after a logged failure."""
        t0 = time.perf_counter()
        features = self.features.build(scene)
        report.timings_ms["features"] = (time.perf_counter() - t0) * 1000.0
        try:
            # no autograd bookkeeping (the step never backpropagates); the configured precision
            with torch.inference_mode(), autocast(self._autocast_dtype, self._device):
                decoder, plan = self._forward_model(features.tensors(self.config.device))
        except Exception as error:  # any model failure falls back; the cause is logged and reported
            self._note(report, f"model failed ({type(error).__name__}: {error}); planning without it")
            return None, features
        levels = sorted(int(k.split("_")[1]) for k in decoder if k.startswith("level_") and k.endswith("_interactions"))
        last = levels[-1]
        positions = decoder[f"level_{last}_interactions"][0, ..., :2].cpu().double().numpy()
        scores = decoder[f"level_{last}_scores"][0].cpu().double().numpy()
        plan_np = plan[0].cpu().double().numpy()
        valid = decoder["agent_valid"][0].cpu().numpy()
        if not (
            np.isfinite(positions[valid]).all() and np.isfinite(scores[valid]).all() and np.isfinite(plan_np).all()
        ):
            self._note(report, "model returned non-finite outputs; planning without it")
            return None, features
        tokens = ("ego",) + tuple(features.neighbor_tokens[: int(valid.sum()) - 1])
        index = np.flatnonzero(valid)
        report.agent_tokens = tokens
        report.agent_entropy = np.stack(
            [decoder[f"level_{k}_entropy"][0].cpu().double().numpy()[index] for k in levels]
        )
        active = np.stack([decoder[f"level_{k}_active"][0].cpu().numpy()[index] for k in levels])  # (L, A)
        decoded_everywhere = active.all(axis=0)
        report.frozen_after_level = np.where(decoded_everywhere, -1, np.argmin(active, axis=0) - 1)
        report.agent_decodes = int(decoder["agent_decodes"].sum()) if "agent_decodes" in decoder else 0
        valid_rows = valid.copy()
        positions = np.where(valid_rows[:, None, None, None], positions, 0.0)
        return {
            "level": {"positions": positions, "scores": np.where(valid_rows[:, None], scores, 0.0)},
            "plan": plan_np,
        }, features

    def _choose(
        self, scene, ego_state, times, candidates, sources, prior, forecasts, scoring_map, report, committed_lane_id
    ):
        cfg = self.config
        steps = len(times) - 1
        report.candidate_sources = list(sources)
        if not candidates:
            self._note(report, "no candidate trajectories (no model output and no route for proposals); stopping")
            return self._stop(scene, ego_state, times, scoring_map, report, "fallback_stop")
        poses = np.concatenate(candidates, axis=0)
        report.candidate_poses = poses
        report.candidate_prior = np.concatenate(prior)
        finite = np.isfinite(poses).all(axis=(1, 2))
        if not finite.all():
            self._note(report, f"{int((~finite).sum())} candidates were not finite and were discarded")
            poses = np.where(finite[:, None, None], poses, poses[np.argmax(finite)] if finite.any() else 0.0)
        if not finite.any():
            return self._stop(scene, ego_state, times, scoring_map, report, "fallback_stop")
        scoring_steps = int(round(cfg.scorer.horizon_s / cfg.dt_s))
        with timed(report.timings_ms, "rollouts"):
            rollout = simulate_tracking(poses, ego_state, scoring_steps, cfg.lqr, cfg.bicycle, cfg.vehicle)
        with timed(report.timings_ms, "metrics"):
            driven = max(int(scene.iteration), 0) if cfg.comfort_from_simulation_start else None
            scores = self.scorer.score(
                rollout, forecasts, scoring_map, timings_ms=report.timings_ms, history=scene.ego, driven_steps=driven
            )
        total = np.where(finite, np.nan_to_num(scores.total, nan=0.0), -1.0)
        report.scores = scores
        # the best total less the cost of a change of plan, ties (to SCORE_TIE_TOLERANCE: rounding noise, e.g. of
        # UTM-scale coordinates) broken by the model's prior, then by candidate order
        continuing = scoring_map.lanes_following(committed_lane_id)
        ranked = total - cfg.proposals.lane_change_cost * _changes_plan(report.candidate_lane_ids, continuing)
        tied = ranked >= ranked.max() - SCORE_TIE_TOLERANCE
        best = int(np.lexsort((-report.candidate_prior, ~tied))[0])
        report.chosen = best
        report.lane_change_lane_id = report.candidate_lane_ids[best] or None
        collides_soon = scores.time_to_at_fault_collision_s[best] <= cfg.emergency_time_s
        if total[best] <= cfg.min_total_score:
            self._note(report, "every candidate scores 0; stopping")
            return self._stop(scene, ego_state, times, scoring_map, report, "fallback_stop", hard=collides_soon)
        if collides_soon and abs(ego_state.speed_mps) <= cfg.emergency_max_speed_mps:
            self._note(
                report,
                f"emergency stop: the best candidate collides at fault in "
                f"{scores.time_to_at_fault_collision_s[best]:.1f} s",
            )
            return self._stop(scene, ego_state, times, scoring_map, report, "emergency_stop", hard=True)
        trajectory = PlannedTrajectory.from_poses(times, poses[best, : steps + 1], ego_state.speed_mps)
        if not trajectory.is_finite():
            self._note(report, "the chosen trajectory is not finite; stopping")
            return self._stop(scene, ego_state, times, scoring_map, report, "fallback_stop")
        report.decision = "scored"
        return trajectory

    def _stop(
        self, scene, ego_state, times, scoring_map, report, decision: str, hard: bool = False
    ) -> PlannedTrajectory:
        """Brake at ``braking_deceleration_mps2`` to a standstill, along the route path where the ego follows it,
        straight ahead otherwise; ``hard`` (a collision ahead) with ``stop_for_tracker``: :func:`tracked_stop`."""
        report.decision = decision
        report.chosen = -1
        report.lane_change_lane_id = None  # a stop ends a lane change under way
        speed0 = max(ego_state.speed_mps, 0.0)
        decel = self.config.braking_deceleration_mps2
        if hard and self.config.stop_for_tracker:
            return tracked_stop(ego_state, times, decel, self.config.lqr)
        t, distance, speed, accel = braking_profile(speed0, times, decel)
        anchor = ego_state.pose
        path = scoring_map.route_path
        pose = None
        if path is not None and speed0 > 0.0:
            s0, d0 = path.project(anchor[None, :2])
            _, path_heading = path.sample(s0)
            if abs(np.angle(np.exp(1j * (path_heading[0] - anchor[2])))) < np.deg2rad(30.0):
                xy, heading = path.sample(s0[0] + distance)
                xy = xy + d0[0] * np.stack([-np.sin(heading), np.cos(heading)], -1)
                xy[0] = anchor[:2]
                pose = np.concatenate([xy, headings_from_positions(xy, anchor[2], min_step_m=0.02)[:, None]], -1)
        if pose is None:
            return straight_stop(anchor, speed0, times, decel)
        return PlannedTrajectory(
            times, pose, speed, accel, np.concatenate([np.diff(np.unwrap(pose[:, 2])) / np.diff(t), [0.0]])
        )


def _changes_plan(candidate_lane_ids: List[str], continuing_lane_ids: Tuple[str, ...]) -> np.ndarray:
    """``(C,)`` 1.0 for the candidates that change the plan (each pays ``ProposalConfig.lane_change_cost``), 0.0 for
    the others: without a lane change under way (no lane in ``continuing_lane_ids``, the lane of the one begun and
    its next segments, is proposed), those that start one; with one, those that do not go on into its lane
    (staying, turning back or the other side)."""
    lanes = np.asarray(candidate_lane_ids, dtype=object)
    goes_on = np.isin(lanes, np.array(continuing_lane_ids, dtype=object)) & (lanes != "")
    if goes_on.any():
        return (~goes_on).astype(np.float64)
    return (lanes != "").astype(np.float64)


def braking_profile(
    speed_mps: float, time_s: np.ndarray, deceleration_mps2: float
) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Constant braking from ``speed_mps`` to a standstill on the time axis ``time_s`` (``time_s[0]`` = now):
    elapsed time [s], distance travelled [m], speed [m/s] and acceleration [m/s^2], each ``(N,)``."""
    t = np.asarray(time_s, dtype=np.float64) - time_s[0]
    speed0 = max(float(speed_mps), 0.0)
    stop_time = speed0 / deceleration_mps2
    tt = np.minimum(t, stop_time)
    distance = speed0 * tt - 0.5 * deceleration_mps2 * tt**2
    speed = np.maximum(speed0 - deceleration_mps2 * t, 0.0)
    accel = np.where(t < stop_time, -deceleration_mps2, 0.0) if speed0 > 0 else np.zeros_like(t)
    return t, distance, speed, accel


#: :func:`tracked_stop`'s braking command ``-(gain * v + damping * a)`` [m/s^2], within +-deceleration: a gain of 4
#: per second and a damping of 0.6 of the current acceleration bring the tracker's kinematic bicycle (its
#: acceleration lags the command by 0.2 s) from 4 m/s to below 0.05 m/s in 1.6 s and 3.0 m and hold it there (a
#: braking profile: 4.4 m, still creeping after 4 s; PDM-Closed's gain of 10 with no damping: 1.5 m, then
#: backwards at 0.65 m/s).
TRACKED_STOP_GAIN_PER_S = 4.0
TRACKED_STOP_DAMPING = 0.6
#: :func:`tracked_stop`'s commanding reference lasts this many tracker look-aheads (2 s); nearer than 1.5 the
#: tracker's fit of the speed 1 s ahead sees the far end and the ego drives on.
TRACKED_STOP_COMMAND_HORIZONS = 2


def tracked_stop(
    state: EgoDynamicState, time_s: np.ndarray, deceleration_mps2: float, lqr: LQRConfig
) -> PlannedTrajectory:
    """A reference straight along the ego's heading that the LQR tracker brakes along as hard as
    ``deceleration_mps2`` allows, on the absolute time axis ``time_s`` (``time_s[0]`` = now).

    The tracker's longitudinal LQR (nuPlan's, :mod:`nuplan_te_planner.control.tracker`) commands
    ``-gain * (v - v_ref)`` with ``v_ref`` the reference's speed ``tracking_horizon`` steps ahead and
    ``gain = b q / (b^2 q + r)`` (``b`` the horizon [s]; 10/11 per second with nuPlan's weights). A braking profile
    reaches 0 within that second below ``deceleration / gain`` and so asks for only ``gain * v``. This reference
    keeps the constant speed ``v - command / gain`` (behind the ego when that is negative) so that the tracker
    commands the braking itself, as PDM-Closed's emergency brake does, tapered near a standstill
    (:data:`TRACKED_STOP_GAIN_PER_S`, :data:`TRACKED_STOP_DAMPING`); at or below the tracker's stopping speed the
    same command through its stopping controller's gain. The next step replans from the new state. After 2 s
    (:data:`TRACKED_STOP_COMMAND_HORIZONS`) the reference lies where a braking profile at ``deceleration_mps2``
    comes to rest, so that the trajectory's far end (what the open-loop metrics compare) is a stop ahead.
    """
    horizon_s = lqr.tracking_horizon * lqr.discretization_time_s
    gain = horizon_s * lqr.q_longitudinal / (horizon_s**2 * lqr.q_longitudinal + lqr.r_longitudinal)
    speed0 = float(state.speed_mps)
    # braking, or releasing the brake where the lagging deceleration would roll the ego backwards
    command = float(
        np.clip(
            -(TRACKED_STOP_GAIN_PER_S * speed0 + TRACKED_STOP_DAMPING * float(state.acceleration_mps2)),
            -deceleration_mps2,
            deceleration_mps2,
        )
    )
    # above the stopping speed the LQR commands -gain (v - v_ref); below it the stopping controller, -k (v - v_ref)
    stopping = speed0 <= lqr.stopping_velocity_mps
    reference_speed = speed0 + command / (lqr.stopping_proportional_gain if stopping else gain)
    t, braked_m, braked_speed, braked_accel = braking_profile(speed0, time_s, deceleration_mps2)
    # past twice the tracker's look-ahead the reference is where a stop at that rate comes to rest: the tracker's fit
    # of the reference speed 1 s ahead does not see it, and the trajectory's far end stays where the ego will be
    commanded = t <= TRACKED_STOP_COMMAND_HORIZONS * horizon_s + 1e-9
    poses = _straight_ahead(state.pose, np.where(commanded, reference_speed * t, braked_m))
    speed = np.where(commanded, reference_speed, braked_speed)
    accel = np.where(commanded, 0.0, braked_accel)
    return PlannedTrajectory(np.asarray(time_s, dtype=np.float64), poses, speed, accel, np.zeros_like(t))


def _straight_ahead(pose: np.ndarray, distance_m: np.ndarray) -> np.ndarray:
    """``(N, 3)`` poses ``distance_m`` ``(N,)`` ahead of ``pose`` (rear axle x, y, heading) along its heading."""
    pose = np.asarray(pose, dtype=np.float64)
    direction = np.array([math.cos(pose[2]), math.sin(pose[2])])
    xy = pose[None, :2] + np.asarray(distance_m, dtype=np.float64)[:, None] * direction[None]
    return np.concatenate([xy, np.full((len(xy), 1), pose[2])], -1)


def straight_stop(
    pose: np.ndarray, speed_mps: float, time_s: np.ndarray, deceleration_mps2: float
) -> PlannedTrajectory:
    """Brake at ``deceleration_mps2`` to a standstill straight ahead of ``pose`` (rear axle x, y, heading, global
    frame), on the absolute time axis ``time_s`` (``time_s[0]`` = now). The last-resort trajectory: it needs no map.
    """
    t, distance, speed, accel = braking_profile(speed_mps, time_s, deceleration_mps2)
    poses = _straight_ahead(pose, distance)
    return PlannedTrajectory(np.asarray(time_s, dtype=np.float64), poses, speed, accel, np.zeros_like(t))
