"""A Synth14 scenario: map, route, a 15 s log (plus 3 s of past) at 0.1 s, traffic lights, and Scenes cut from it.

Log step 0 is 3 s before the scenario starts; the simulation runs from ``start_step`` (30) for ``duration_steps``
(150) steps, as nuPlan's 15 s scenarios with their history buffer; the log goes on for 8 s more (the expert's future
that nuPlan's open-loop metrics compare with at the last sampled frames). The ego is logged at the rear axle (nuPlan's
reference point), agents at their box centres; all in the global frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from nuplan_te_planner.angles import wrap_angle
from nuplan_te_planner.control import PACIFICA
from nuplan_te_planner.scenarios.map import ScenarioMap
from nuplan_te_planner.scenarios.traffic import Actor, IDMParameters, TrafficStates, simulate
from nuplan_te_planner.scene import AgentsHistory, EgoHistory, Scene, TrafficLightStatus

DT_S = 0.1
PAST_STEPS = 30
DURATION_STEPS = 150
FUTURE_STEPS = 80  # the log runs 8 s past the scenario's end, as nuPlan's database does (open-loop metrics need it)
LOG_STATES = PAST_STEPS + DURATION_STEPS + FUTURE_STEPS + 1
HISTORY_STEPS = 21  # what a Scene carries: 2 s of past and the present


@dataclass(frozen=True)
class EgoLog:
    """The ego expert over the log: rear-axle pose ``(T, 3)``, body velocity / acceleration ``(T, 2)``, steering
    ``(T,)``."""

    pose: np.ndarray
    velocity_body: np.ndarray
    acceleration_body: np.ndarray
    steering_angle: np.ndarray


@dataclass(frozen=True)
class Scenario:
    """One seeded scenario.

    :param token: unique name, ``<type>_<seed>``. :param scenario_type: the Test14 type it stands for.
    :param map: every map element. :param route_roadblock_ids: the ego's route.
    :param time_s: ``(T,)`` log times. :param ego: the expert. :param agents: the other actors over the log.
    :param lights: light-controlled connector id -> ``(T,)`` state per log step.
    :param agent_actors: the traffic-model actors behind ``agents`` (paths for reactive runs), same order.
    :param ego_actor: the traffic-model actor that drove the expert (its path follows the route).
    :param traffic_start_step: the log step at which ``agent_actors`` are in their initial state (reactive runs
        replay the traffic model from there, with the expert driving the ego).
    :param replayed_agents: indices of the agents that replay the log in reactive runs instead of reacting
        (recorded logs: pedestrians, static objects, vehicles that appear after the start).
    :param traffic_idm: the traffic model's settings for reactive runs (None: the defaults, :class:`IDMParameters`).
    """

    token: str
    scenario_type: str
    seed: int
    map: ScenarioMap
    route_roadblock_ids: Tuple[str, ...]
    time_s: np.ndarray
    ego: EgoLog
    agents: AgentsHistory
    lights: Dict[str, np.ndarray]
    agent_actors: Tuple[Actor, ...]
    ego_actor: Actor
    start_step: int = PAST_STEPS
    duration_steps: int = DURATION_STEPS
    traffic_start_step: int = 0
    replayed_agents: Tuple[int, ...] = ()
    traffic_idm: Optional[IDMParameters] = None

    @property
    def end_step(self) -> int:
        return self.start_step + self.duration_steps

    def light_states(self, step: int) -> Dict[str, int]:
        return {lane: int(states[step]) for lane, states in self.lights.items()}

    def expert_history(self, step: int) -> EgoHistory:
        lo = step - HISTORY_STEPS + 1
        return EgoHistory(
            time_s=self.time_s[lo : step + 1],
            pose=self.ego.pose[lo : step + 1],
            velocity_body=self.ego.velocity_body[lo : step + 1],
            acceleration_body=self.ego.acceleration_body[lo : step + 1],
            steering_angle=self.ego.steering_angle[lo : step + 1],
        )

    def agents_window(self, step: int) -> AgentsHistory:
        lo = step - HISTORY_STEPS + 1
        a = self.agents
        return AgentsHistory(
            a.track_tokens,
            a.agent_type,
            a.observed[lo : step + 1],
            a.pose[lo : step + 1],
            a.velocity[lo : step + 1],
            a.size[lo : step + 1],
        )

    def scene(
        self,
        step: int,
        ego: Optional[EgoHistory] = None,
        agents: Optional[AgentsHistory] = None,
        radius_m: float = 60.0,
    ) -> Scene:
        """The Scene at log ``step`` (the expert and the logged agents unless given)."""
        ego = ego if ego is not None else self.expert_history(step)
        agents = agents if agents is not None else self.agents_window(step)
        context = self.map.context(ego.current_pose[:2], radius_m, self.route_roadblock_ids, self.light_states(step))
        return Scene(ego, agents, context, self.route_roadblock_ids, iteration=step - self.start_step)


def light_cycle(steps: int, schedule: Sequence[Tuple[float, int]], dt: float = DT_S) -> np.ndarray:
    """``(steps,)`` light states from ``[(from time [s], state), ...]`` (log time, ascending)."""
    t = np.arange(steps) * dt
    out = np.full(steps, int(TrafficLightStatus.GREEN))
    for start, state in schedule:
        out[t >= start] = int(state)
    return out


def build_scenario(
    token: str,
    scenario_type: str,
    seed: int,
    scenario_map: ScenarioMap,
    route_roadblock_ids: Sequence[str],
    ego_actor: Actor,
    agent_actors: Sequence[Actor],
    lights: Optional[Dict[str, np.ndarray]] = None,
    idm: Optional[IDMParameters] = None,
) -> Scenario:
    """Run the traffic model for the whole log (the ego expert is actor 0) and package the result."""
    steps = PAST_STEPS + DURATION_STEPS + FUTURE_STEPS
    lights = dict(lights or {})
    lights = {k: np.resize(v, steps + 1) if len(v) < steps + 1 else v[: steps + 1] for k, v in lights.items()}
    actors = [ego_actor, *agent_actors]
    states = simulate(actors, steps, DT_S, lights, idm or IDMParameters())
    ego = _ego_log(states)
    agents = _agents_log(states, agent_actors, token)
    return Scenario(
        token=token,
        scenario_type=scenario_type,
        seed=seed,
        map=scenario_map,
        route_roadblock_ids=tuple(route_roadblock_ids),
        time_s=np.arange(steps + 1) * DT_S,
        ego=ego,
        agents=agents,
        lights=lights,
        agent_actors=tuple(agent_actors),
        ego_actor=ego_actor,
    )


def _ego_log(states: TrafficStates) -> EgoLog:
    """Actor 0 follows its path with its rear axle (``center_offset_m``): the path point is the logged rear axle."""
    rear = states.reference_pose[:, 0]
    heading = np.unwrap(rear[:, 2])
    yaw_rate = np.gradient(heading, DT_S)
    speed = states.speed_mps[:, 0]
    steering = np.where(speed > 0.3, np.arctan(PACIFICA.wheel_base_m * yaw_rate / np.maximum(speed, 0.3)), 0.0)
    return EgoLog(
        pose=np.concatenate([rear[:, :2], wrap_angle(heading)[:, None]], 1),
        velocity_body=np.stack([speed, np.zeros_like(speed)], 1),
        acceleration_body=np.stack([states.acceleration_mps2[:, 0], np.zeros_like(speed)], 1),
        steering_angle=steering,
    )


def _agents_log(states: TrafficStates, actors: Sequence[Actor], token: str) -> AgentsHistory:
    t = states.pose.shape[0]
    pose = states.pose[:, 1:]
    speed = states.speed_mps[:, 1:]
    heading = pose[..., 2]
    velocity = speed[..., None] * np.stack([np.cos(heading), np.sin(heading)], -1)
    size = np.broadcast_to(np.array([[a.length_m, a.width_m] for a in actors]).reshape(1, -1, 2), (t, len(actors), 2))
    tokens: List[str] = [f"{token}_agent_{i}" for i in range(len(actors))]
    return AgentsHistory(
        tuple(tokens),
        np.array([int(a.agent_type) for a in actors], dtype=np.int64).reshape(-1),
        np.ones((t, len(actors)), dtype=bool),
        pose,
        velocity,
        size.copy(),
    )


__all__ = [
    "DT_S",
    "DURATION_STEPS",
    "FUTURE_STEPS",
    "PAST_STEPS",
    "EgoLog",
    "Scenario",
    "build_scenario",
    "light_cycle",
]
