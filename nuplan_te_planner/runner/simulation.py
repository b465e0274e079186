"""Devkit-free runs of a planner on a scenario in nuPlan's three challenges.

* ``open_loop_boxes``: the ego follows the expert log; the planner is asked at the frames nuPlan's open-loop metrics
  sample (every 1 s), agents replay the log.
* ``closed_loop_nonreactive_agents``: every 0.1 s the planner's trajectory is tracked for one step by nuPlan's LQR
  tracker + kinematic bicycle (:func:`nuplan_te_planner.control.simulate_tracking`); agents replay the log.
* ``closed_loop_reactive_agents``: the same ego; the agents are re-simulated by the traffic model along their logged
  paths (IDM, lights, conflicts) and react to the ego, as nuPlan's IDM agents do.

A planner that raises or returns a non-finite or too short trajectory does not stop the run: the step falls back to
braking in place, and the failure is counted in the run's ``planner_failures``.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import List, Tuple

import numpy as np

from nuplan_te_planner.control import PACIFICA, EgoDynamicState, Rollout, simulate_tracking
from nuplan_te_planner.planner import PlannedTrajectory
from nuplan_te_planner.runner.planners import RunnerPlanner
from nuplan_te_planner.scenarios.scenario import DT_S, HISTORY_STEPS, Scenario
from nuplan_te_planner.scenarios.traffic import IDMParameters, TrafficSimulation
from nuplan_te_planner.scene import AgentsHistory, EgoHistory

logger = logging.getLogger(__name__)

CHALLENGES = ("open_loop_boxes", "closed_loop_nonreactive_agents", "closed_loop_reactive_agents")
OPEN_LOOP_SAMPLE_STEPS = 10  # nuPlan's open-loop metrics compare at 1 Hz


@dataclass
class RunHistory:
    """What happened in one run, over the scenario's steps ``start .. end`` (``N + 1`` states).

    :param ego: the ego's states as a one-candidate :class:`Rollout` (rear axle, global frame).
    :param agent_pose: ``(N + 1, A, 3)`` agents' box centres. :param agent_speed: ``(N + 1, A)``.
    :param planned: ``(log step, trajectory)`` of every planner call.
    :param runtime_s: wall time of every planner call.
    """

    scenario: Scenario
    challenge: str
    planner: str
    ego: Rollout
    agent_pose: np.ndarray
    agent_speed: np.ndarray
    planned: List[Tuple[int, PlannedTrajectory]] = field(default_factory=list)
    runtime_s: List[float] = field(default_factory=list)
    planner_failures: int = 0


def _expert_state(scenario: Scenario, step: int) -> EgoDynamicState:
    log = scenario.ego
    yaw_rate = float(np.angle(np.exp(1j * (log.pose[step, 2] - log.pose[step - 1, 2])))) / DT_S if step else 0.0
    return EgoDynamicState(
        log.pose[step].copy(),
        float(log.velocity_body[step, 0]),
        float(log.acceleration_body[step, 0]),
        float(log.steering_angle[step]),
        yaw_rate,
    )


def _safe(trajectory: PlannedTrajectory, time_now: float, state: EgoDynamicState) -> Tuple[np.ndarray, bool]:
    """The reference poses at 0.1 s from now for the tracker, and whether the planner's trajectory was usable."""
    ok = (
        trajectory is not None
        and trajectory.is_finite()
        and len(trajectory.time_s) >= 4
        and trajectory.time_s[0] <= time_now + 1e-6
        and trajectory.time_s[-1] >= time_now + 0.3
    )
    if ok:
        t = time_now + np.arange(0, int(round((trajectory.time_s[-1] - time_now) / DT_S)) + 1) * DT_S
        t = t[t <= trajectory.time_s[-1] + 1e-9]
        heading = np.unwrap(trajectory.pose[:, 2])
        pose = np.stack(
            [
                np.interp(t, trajectory.time_s, trajectory.pose[:, 0]),
                np.interp(t, trajectory.time_s, trajectory.pose[:, 1]),
                np.interp(t, trajectory.time_s, heading),
            ],
            axis=1,
        )
        if len(pose) >= 4:
            return pose, True
    return np.repeat(state.pose[None], 81, axis=0), False  # stand still: the tracker brakes towards it


def run(scenario: Scenario, planner: RunnerPlanner, challenge: str) -> RunHistory:
    """Simulate ``planner`` on ``scenario`` in ``challenge`` (one of :data:`CHALLENGES`)."""
    if challenge not in CHALLENGES:
        raise ValueError(f"challenge must be one of {CHALLENGES}, got {challenge!r}")
    planner.initialize(scenario)
    if challenge == "open_loop_boxes":
        return _open_loop(scenario, planner)
    return _closed_loop(scenario, planner, reactive=challenge == "closed_loop_reactive_agents")


def _call(planner: RunnerPlanner, scene, step: int, runtime_s: List[float]):
    start = time.perf_counter()
    try:
        trajectory = planner.plan(scene, step)
    except Exception as error:  # a planner failure must not end the simulation; it is logged and counted
        logger.warning("%s failed at log step %d: %s: %s", planner.name, step, type(error).__name__, error)
        trajectory = None
    runtime_s.append(time.perf_counter() - start)
    return trajectory


def _open_loop(scenario: Scenario, planner: RunnerPlanner) -> RunHistory:
    s, e = scenario.start_step, scenario.end_step
    log = scenario.ego
    ego = _log_rollout(scenario, s, e)
    history = RunHistory(
        scenario,
        "open_loop_boxes",
        planner.name,
        ego,
        scenario.agents.pose[s : e + 1],
        np.linalg.norm(scenario.agents.velocity[s : e + 1], axis=-1),
    )
    for step in range(s, e, OPEN_LOOP_SAMPLE_STEPS):
        scene = scenario.scene(step)
        trajectory = _call(planner, scene, step, history.runtime_s)
        _, ok = _safe(trajectory, scene.time_s, _expert_state(scenario, step))
        if not ok:
            history.planner_failures += 1
            trajectory = PlannedTrajectory.from_poses(
                scene.time_s + np.arange(81) * DT_S, np.repeat(log.pose[step][None], 81, axis=0), 0.0
            )
        history.planned.append((step, trajectory))
    return history


def _log_rollout(scenario: Scenario, s: int, e: int) -> Rollout:
    log = scenario.ego
    heading = np.unwrap(log.pose[s : e + 1, 2])
    yaw_rate = np.gradient(heading, DT_S)
    return Rollout(
        time_s=np.arange(e - s + 1) * DT_S,
        pose=log.pose[None, s : e + 1],
        speed_mps=log.velocity_body[None, s : e + 1, 0],
        acceleration_mps2=log.acceleration_body[None, s : e + 1, 0],
        steering_angle_rad=log.steering_angle[None, s : e + 1],
        yaw_rate_rps=yaw_rate[None],
        yaw_acceleration_rps2=np.gradient(yaw_rate, DT_S)[None],
    )


def _closed_loop(scenario: Scenario, planner: RunnerPlanner, reactive: bool) -> RunHistory:
    s, e = scenario.start_step, scenario.end_step
    log = scenario.ego
    n_log = len(scenario.time_s)
    # ego arrays over the log: the expert before the start, the simulation from then on
    pose, speed = log.pose.copy(), log.velocity_body[:, 0].copy()
    accel, steer = log.acceleration_body[:, 0].copy(), log.steering_angle.copy()
    yaw_rate = np.zeros(n_log)
    yaw_accel = np.zeros(n_log)
    agents = scenario.agents
    agent_pose = agents.pose.copy()
    agent_speed = np.linalg.norm(agents.velocity, axis=-1)
    traffic = None
    if reactive:
        t0 = scenario.traffic_start_step
        lights = {lane: states[t0:] for lane, states in scenario.lights.items()}
        traffic = TrafficSimulation(
            (scenario.ego_actor, *scenario.agent_actors),
            DT_S,
            lights,
            scenario.traffic_idm or IDMParameters(),
            external_index=0,
        )
        replayed = np.asarray(scenario.replayed_agents, dtype=np.int64)
        for k in range(t0, s):  # replay the past with the expert as the external actor
            _replay(traffic, replayed, agent_pose, agent_speed, agents.observed, k)
            traffic.step(PACIFICA.center_pose(log.pose[k]), float(log.velocity_body[k, 0]))
        agent_pose[s] = traffic.pose[1:]
        agent_speed[s] = traffic.v[1:]
        agent_pose[s, replayed] = agents.pose[s, replayed]
        agent_speed[s, replayed] = np.linalg.norm(agents.velocity[s, replayed], axis=-1)
    state = _expert_state(scenario, s)
    yaw_rate[s] = state.yaw_rate_rps
    planned: List[Tuple[int, PlannedTrajectory]] = []
    runtime_s: List[float] = []
    failures = 0
    for step in range(s, e):
        lo = step - HISTORY_STEPS + 1
        ego_history = EgoHistory(
            time_s=scenario.time_s[lo : step + 1],
            pose=pose[lo : step + 1],
            velocity_body=np.stack([speed[lo : step + 1], np.zeros(step + 1 - lo)], 1),
            acceleration_body=np.stack([accel[lo : step + 1], np.zeros(step + 1 - lo)], 1),
            steering_angle=steer[lo : step + 1],
        )
        window = _agents_window(agents, agent_pose, agent_speed, lo, step) if reactive else None
        scene = scenario.scene(step, ego=ego_history, agents=window)
        trajectory = _call(planner, scene, step, runtime_s)
        reference, ok = _safe(trajectory, scene.time_s, state)
        if ok:
            planned.append((step, trajectory))
        else:
            failures += 1
        rollout = simulate_tracking(reference[None], state, 1)
        nxt = step + 1
        pose[nxt] = rollout.pose[0, 1]
        speed[nxt] = rollout.speed_mps[0, 1]
        accel[nxt] = rollout.acceleration_mps2[0, 1]
        steer[nxt] = rollout.steering_angle_rad[0, 1]
        yaw_rate[nxt] = rollout.yaw_rate_rps[0, 1]
        yaw_accel[nxt] = rollout.yaw_acceleration_rps2[0, 1]
        state = EgoDynamicState(
            pose[nxt].copy(), float(speed[nxt]), float(accel[nxt]), float(steer[nxt]), float(yaw_rate[nxt])
        )
        if traffic is not None:
            _replay(traffic, replayed, agent_pose, agent_speed, agents.observed, step)
            traffic.step(PACIFICA.center_pose(pose[step]), float(speed[step]))
            agent_pose[nxt] = traffic.pose[1:]
            agent_speed[nxt] = traffic.v[1:]
            agent_pose[nxt, replayed] = agents.pose[nxt, replayed]
            agent_speed[nxt, replayed] = np.linalg.norm(agents.velocity[nxt, replayed], axis=-1)
    ego = Rollout(
        time_s=np.arange(e - s + 1) * DT_S,
        pose=pose[None, s : e + 1],
        speed_mps=speed[None, s : e + 1],
        acceleration_mps2=accel[None, s : e + 1],
        steering_angle_rad=steer[None, s : e + 1],
        yaw_rate_rps=yaw_rate[None, s : e + 1],
        yaw_acceleration_rps2=yaw_accel[None, s : e + 1],
    )
    challenge = "closed_loop_reactive_agents" if reactive else "closed_loop_nonreactive_agents"
    return RunHistory(
        scenario,
        challenge,
        planner.name,
        ego,
        agent_pose[s : e + 1],
        agent_speed[s : e + 1],
        planned,
        runtime_s,
        failures,
    )


def _replay(
    traffic: TrafficSimulation,
    replayed: np.ndarray,
    agent_pose: np.ndarray,
    agent_speed: np.ndarray,
    observed: np.ndarray,
    step: int,
) -> None:
    """Agents that replay the log take their logged state of ``step`` in the traffic model (actor = agent + 1,
    the ego is actor 0); those not observed then are hidden from the others."""
    if len(replayed):
        traffic.set_states(
            replayed + 1, agent_pose[step, replayed], agent_speed[step, replayed], observed[step, replayed]
        )


def _agents_window(agents: AgentsHistory, pose: np.ndarray, speed: np.ndarray, lo: int, step: int) -> AgentsHistory:
    heading = pose[lo : step + 1, :, 2]
    velocity = speed[lo : step + 1, :, None] * np.stack([np.cos(heading), np.sin(heading)], -1)
    return AgentsHistory(
        agents.track_tokens,
        agents.agent_type,
        agents.observed[lo : step + 1],
        pose[lo : step + 1],
        velocity,
        agents.size[lo : step + 1],
    )
