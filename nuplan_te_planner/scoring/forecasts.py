"""Other agents' futures for scoring, from the model's predictions or by constant velocity (global frame).

Four sources (:data:`FORECAST_MODES`):

* ``most_likely``: each predicted agent follows its most probable mode of the last game level;
* ``weighted``: each predicted agent keeps all its modes with their probabilities; the scorer takes the expectation
  of its collision and TTC metrics over them (agents independent);
* ``constant_velocity``: everybody keeps its current velocity (PDM-Closed's forecast);
* ``hedged``: each predicted agent has two futures, its most probable mode and constant velocity, and the scorer
  takes the worst of the two (:attr:`AgentForecasts.worst_case`): a candidate must be safe against what the model
  predicts and against what PDM-Closed assumes. For a model whose predictions are not yet to be trusted alone.

Agents the model does not predict (neighbour rows beyond its ``neighbors`` setting, agents the feature builder
skipped) move at constant velocity; static objects stay where they are. A predicted vehicle or cyclist never
reverses (:func:`without_reversing`): a step of its predicted path that points backwards is taken out.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Optional, Tuple

import numpy as np

from nuplan_te_planner.scene import AgentType, Scene

FORECAST_MODES = ("most_likely", "weighted", "constant_velocity", "hedged")


@dataclass(frozen=True)
class AgentForecasts:
    """``A`` agents x ``M`` modes x ``T + 1`` steps (index 0 = now), global frame.

    :param track_tokens: the agents' tokens. :param agent_type: ``(A,)`` :class:`AgentType`.
    :param size_m: ``(A, 2)`` length, width [m].
    :param pose: ``(A, M, T + 1, 3)`` box centre x, y [m], heading [rad].
    :param speed_mps: ``(A, M, T + 1)`` speed [m/s].
    :param probability: ``(A, M)``, each row sums to 1 (unused modes have 0).
    :param from_model: ``(A,)`` whether the future came from the model.
    :param worst_case: False: the modes are alternatives with the given probabilities, the scorer takes expectations
        over them. True: every mode is a hypothesis the ego must be safe against, the scorer counts a collision or a
        TTC violation with an agent when it happens in any of its modes (``probability`` then only ranks the modes).
    """

    track_tokens: Tuple[str, ...]
    agent_type: np.ndarray
    size_m: np.ndarray
    pose: np.ndarray
    speed_mps: np.ndarray
    probability: np.ndarray
    from_model: np.ndarray
    worst_case: bool = False

    def mode_weights(self) -> np.ndarray:
        """``(A, M)`` what a violation in each mode counts for the scorer: the probabilities, or 1 for every mode
        when :attr:`worst_case` (the scorer clips the per-agent sum at 1)."""
        return np.ones_like(self.probability) if self.worst_case else self.probability

    def __len__(self) -> int:
        return len(self.track_tokens)

    @property
    def num_steps(self) -> int:
        return self.pose.shape[2] - 1


def present_agents(scene: Scene) -> np.ndarray:
    """Indices of the agents observed now with a finite current state."""
    agents = scene.agents
    if len(agents) == 0:
        return np.zeros(0, dtype=np.int64)
    now = agents.observed[-1]
    finite = (
        np.isfinite(agents.pose[-1]).all(-1)
        & np.isfinite(agents.velocity[-1]).all(-1)
        & np.isfinite(agents.size[-1]).all(-1)
    )
    return np.flatnonzero(now & finite)


def headings_from_positions(xy: np.ndarray, initial_heading: np.ndarray, min_step_m: float = 0.05) -> np.ndarray:
    """Headings ``(..., T + 1)`` of position sequences ``(..., T + 1, 2)`` from their displacements; steps shorter than
    ``min_step_m`` keep the previous heading (index 0 takes ``initial_heading``)."""
    step = np.diff(xy, axis=-2)
    moving = np.linalg.norm(step, axis=-1) >= min_step_m
    raw = np.arctan2(step[..., 1], step[..., 0])
    heading = np.concatenate([np.asarray(initial_heading, dtype=np.float64)[..., None], raw], axis=-1)
    valid = np.concatenate([np.ones(moving.shape[:-1] + (1,), bool), moving], axis=-1)
    index = np.where(valid, np.arange(valid.shape[-1]), 0)
    index = np.maximum.accumulate(index, axis=-1)
    return np.take_along_axis(heading, index, axis=-1)


def without_reversing(xy: np.ndarray, initial_heading: np.ndarray, min_step_m: float = 0.05) -> np.ndarray:
    """Position sequences ``(..., T + 1, 2)`` with every step that points backwards (more than 90 deg from the
    direction of the last step of at least ``min_step_m``, at first ``initial_heading``) taken out: the agent waits
    instead and the later steps follow from where it is. A vehicle's predicted future never reverses (a learned
    model's drift on a standing car would otherwise roll it back into whoever waits behind it)."""
    xy = np.asarray(xy, dtype=np.float64)
    steps = np.diff(xy, axis=-2)  # (..., T, 2)
    length = np.linalg.norm(steps, axis=-1)
    unit = steps / np.maximum(length, 1e-12)[..., None]
    long_enough = length >= min_step_m
    forward = np.empty(length.shape, dtype=bool)
    direction = np.stack([np.cos(initial_heading), np.sin(initial_heading)], -1)
    for k in range(steps.shape[-2]):  # only the direction of travel is sequential
        forward[..., k] = (steps[..., k, :] * direction).sum(-1) >= 0.0
        direction = np.where((forward[..., k] & long_enough[..., k])[..., None], unit[..., k, :], direction)
    kept = np.where(forward[..., None], steps, 0.0)
    return np.cumsum(np.concatenate([xy[..., :1, :], kept], axis=-2), axis=-2)


def _speeds(xy: np.ndarray, current_speed: np.ndarray, dt: float) -> np.ndarray:
    step = np.linalg.norm(np.diff(xy, axis=-2), axis=-1) / dt
    return np.concatenate([np.asarray(current_speed, dtype=np.float64)[..., None], step], axis=-1)


def constant_velocity_forecasts(
    scene: Scene, steps: int, dt: float, indices: Optional[np.ndarray] = None
) -> AgentForecasts:
    """Every present agent (or those at ``indices``) at its current velocity; static objects stand still."""
    agents = scene.agents
    idx = present_agents(scene) if indices is None else np.asarray(indices, dtype=np.int64)
    pose_now = agents.pose[-1, idx]
    velocity = agents.velocity[-1, idx].copy()
    agent_type = agents.agent_type[idx]
    velocity[agent_type == AgentType.STATIC_OBJECT] = 0.0
    t = np.arange(steps + 1) * dt
    xy = pose_now[:, None, :2] + velocity[:, None, :] * t[None, :, None]  # (A, T+1, 2)
    heading = np.repeat(pose_now[:, None, 2], steps + 1, axis=1)
    pose = np.concatenate([xy, heading[..., None]], axis=-1)[:, None]
    speed = np.repeat(np.linalg.norm(velocity, axis=-1)[:, None], steps + 1, axis=1)[:, None]
    return AgentForecasts(
        tuple(agents.track_tokens[i] for i in idx),
        agent_type,
        agents.size[-1, idx],
        pose,
        speed,
        np.ones((len(idx), 1)),
        np.zeros(len(idx), dtype=bool),
    )


def model_forecasts(
    scene: Scene,
    neighbor_index: np.ndarray,
    positions_ego: np.ndarray,
    mode_logits: np.ndarray,
    mode: str,
    steps: int,
    dt: float,
) -> AgentForecasts:
    """Forecasts with the model's predictions for the agents it decoded, constant velocity for the rest.

    :param neighbor_index: ``(N,)`` scene-agent index of each neighbour row of the features (-1 = padding).
    :param positions_ego: ``(P, M, 80, 2)`` predicted positions of the first ``P`` neighbour rows, ego frame at the rear
        axle (the model's ``level_K_interactions[..., :2]`` without the ego row), one per 0.1 s from t + 0.1 s.
    :param mode_logits: ``(P, M)`` the decoder's mode scores.
    :param mode: one of :data:`FORECAST_MODES` (``constant_velocity`` ignores the model; ``hedged`` gives each
        predicted agent its most likely mode and its constant-velocity future, mode 0 and 1, to be taken worst case).
    """
    if mode not in FORECAST_MODES:
        raise ValueError(f"forecast mode must be one of {FORECAST_MODES}, got {mode!r}")
    base = constant_velocity_forecasts(scene, steps, dt)
    if mode == "constant_velocity" or len(base) == 0:
        return base
    slot_of = np.full(len(scene.agents), -1, dtype=np.int64)
    slot_of[present_agents(scene)] = np.arange(len(base))
    rows = np.arange(min(len(positions_ego), len(neighbor_index)))
    scene_index = np.asarray(neighbor_index, dtype=np.int64)[rows]
    slots = np.where(scene_index >= 0, slot_of[np.maximum(scene_index, 0)], -1)
    rows, slots = rows[slots >= 0], slots[slots >= 0]
    if len(rows) == 0:
        return base
    num_modes = positions_ego.shape[1]
    predicted_steps = positions_ego.shape[2]
    anchor = scene.ego.current_pose
    c, s = np.cos(anchor[2]), np.sin(anchor[2])
    local = np.asarray(positions_ego[rows], dtype=np.float64)[:, :, : min(steps, predicted_steps)]
    if local.shape[2] < steps:  # hold the last predicted position beyond the model's horizon
        local = np.concatenate([local, np.repeat(local[:, :, -1:], steps - local.shape[2], axis=2)], axis=2)
    world = np.stack(
        [anchor[0] + c * local[..., 0] - s * local[..., 1], anchor[1] + s * local[..., 0] + c * local[..., 1]], -1
    )
    now = base.pose[slots, 0, 0]  # (P, 3)
    xy = np.concatenate([np.repeat(now[:, None, None, :2], num_modes, axis=1), world], axis=2)  # (P, M, T+1, 2)
    drives = np.isin(base.agent_type[slots], (AgentType.VEHICLE, AgentType.BICYCLE))
    if drives.any():
        xy[drives] = without_reversing(xy[drives], np.repeat(now[drives, None, 2], num_modes, axis=1))
    heading = headings_from_positions(xy, np.repeat(now[:, None, 2], num_modes, axis=1))
    speed = _speeds(xy, np.repeat(base.speed_mps[slots, 0, :1], num_modes, axis=1), dt)
    logits = np.asarray(mode_logits[rows], dtype=np.float64)
    prob = np.exp(logits - logits.max(axis=1, keepdims=True))
    prob /= prob.sum(axis=1, keepdims=True)
    if mode in ("most_likely", "hedged"):
        best = np.argmax(prob, axis=1)
        pick = np.arange(len(rows))
        xy, heading, speed = xy[pick, best][:, None], heading[pick, best][:, None], speed[pick, best][:, None]
        prob = np.ones((len(rows), 1))
        num_modes = 1
    if mode == "hedged":  # mode 1: the agent's constant-velocity future, as every other agent's
        xy = np.concatenate([xy, base.pose[slots, :, :, :2]], axis=1)
        heading = np.concatenate([heading, base.pose[slots, :, :, 2]], axis=1)
        speed = np.concatenate([speed, base.speed_mps[slots]], axis=1)
        prob = np.full((len(rows), 2), 0.5)
        num_modes = 2
    pose = np.repeat(base.pose, num_modes, axis=1)
    speeds = np.repeat(base.speed_mps, num_modes, axis=1)
    probability = np.zeros((len(base), num_modes))
    probability[:, 0] = 1.0
    pose[slots] = np.concatenate([xy, heading[..., None]], axis=-1)
    speeds[slots] = speed
    probability[slots] = prob
    from_model = base.from_model.copy()
    from_model[slots] = True
    return AgentForecasts(
        base.track_tokens, base.agent_type, base.size_m, pose, speeds, probability, from_model, mode == "hedged"
    )


def with_hypothesis_mode(
    forecasts: AgentForecasts, rows: np.ndarray, pose: np.ndarray, speed_mps: np.ndarray
) -> AgentForecasts:
    """``forecasts`` (worst case) with one more mode: ``pose`` ``(E, T + 1, 3)`` and ``speed_mps`` ``(E, T + 1)`` for
    the agents at ``rows``, each other agent's most probable mode repeated (which changes nothing worst case); the
    new mode's probability is 0 (a hypothesis ranks below every predicted mode). The agents' current speed stays."""
    best = np.argmax(forecasts.probability, axis=1)
    every = np.arange(len(forecasts))
    extra_pose = forecasts.pose[every, best][:, None].copy()  # (A, 1, T + 1, 3)
    extra_speed = forecasts.speed_mps[every, best][:, None].copy()
    extra_pose[rows, 0] = pose
    extra_speed[rows, 0] = speed_mps
    extra_speed[rows, 0, 0] = forecasts.speed_mps[rows, 0, 0]
    probability = np.concatenate([forecasts.probability, np.zeros((len(forecasts), 1))], axis=1)
    return replace(
        forecasts,
        pose=np.concatenate([forecasts.pose, extra_pose], axis=1),
        speed_mps=np.concatenate([forecasts.speed_mps, extra_speed], axis=1),
        probability=probability,
    )
