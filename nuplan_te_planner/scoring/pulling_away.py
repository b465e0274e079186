"""A vehicle that is pulling away keeps accelerating: a hypothesis the hedged forecasts add (global frame).

A car that starts from a stop line or a queue is slow now and fast in a few seconds. Constant velocity, at the
speed it has now, keeps it creeping (1 m/s: 4 m in 4 s), and a model that has learned mostly steady traffic agrees,
so the ego takes the gap in front of it and, one step later, finds the car there (Synth14 tuning seed 33 of
``starting_left_turn``: the cross traffic pulls away from its stop line at 1.5 m/s^2 while the ego turns left
behind the oncoming car; from then on every candidate collides, the ego stops in its path and is hit).
:func:`with_pulling_away_hypotheses` gives each vehicle (or cyclist) slower than ``max_start_speed_mps`` whose speed
rose by at least ``min_acceleration_mps2`` over the last ``window_s`` one more mode: straight on along its heading,
keeping that acceleration (at most ``max_acceleration_mps2``) up to ``max_speed_mps``. The hedged forecasts are
taken worst case, so a candidate must be safe against it as well as against the model's mode and constant velocity.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nuplan_te_planner.scene import AgentType, Scene
from nuplan_te_planner.scoring.forecasts import AgentForecasts, with_hypothesis_mode


@dataclass(frozen=True)
class PullingAwayConfig:
    """When an agent is taken to keep accelerating, and how (SI units)."""

    #: The speed change is measured over this much of the history [s] (both ends observed).
    window_s: float = 0.5
    min_acceleration_mps2: float = 0.5
    max_acceleration_mps2: float = 2.5
    #: Only agents slower than this now: pulling away from a standstill or a crawl. At speed a tracked velocity's
    #: noise reads as accelerations of several m/s^2 (recorded nuScenes tracks: 3-8 m/s^2 at 8-11 m/s); with a
    #: hypothesis for every such agent the ego ran into an at-fault collision in nuScenes scene-0553 (68.75 -> 0).
    max_start_speed_mps: float = 5.0
    max_speed_mps: float = 15.0

    def __post_init__(self) -> None:
        names = ("window_s", "min_acceleration_mps2", "max_acceleration_mps2", "max_start_speed_mps", "max_speed_mps")
        for name in names:
            if not getattr(self, name) > 0:
                raise ValueError(f"PullingAwayConfig.{name} must be positive, got {getattr(self, name)}")


def observed_acceleration_mps2(scene: Scene, tokens, window_s: float) -> np.ndarray:
    """``(A,)`` the speed change per second of each agent named in ``tokens`` over the last ``window_s`` of the
    scene's history (NaN where it is not observed at both ends or the history is shorter)."""
    agents = scene.agents
    out = np.full(len(tokens), np.nan)
    time_s = scene.ego.time_s
    if len(time_s) < 2 or len(tokens) == 0 or len(agents) == 0:
        return out
    back = int(np.searchsorted(time_s, time_s[-1] - window_s + 1e-6)) - 1
    if back < 0:
        return out
    span = float(time_s[-1] - time_s[back])
    names = np.asarray(agents.track_tokens, dtype=str)
    wanted = np.asarray(tokens, dtype=str)
    order = np.argsort(names)
    at = np.minimum(np.searchsorted(names, wanted, sorter=order), len(names) - 1)
    rows = order[at]
    known = names[rows] == wanted
    columns = rows[known]
    observed = agents.observed[-1, columns] & agents.observed[back, columns]
    speed_now = np.linalg.norm(agents.velocity[-1, columns], axis=-1)
    speed_then = np.linalg.norm(agents.velocity[back, columns], axis=-1)
    change = np.where(observed, (speed_now - speed_then) / span, np.nan)
    out[np.flatnonzero(known)] = change
    return out


def with_pulling_away_hypotheses(
    scene: Scene, forecasts: AgentForecasts, dt: float, config: PullingAwayConfig = PullingAwayConfig()
) -> AgentForecasts:
    """``forecasts`` with one more mode, worst case, for the vehicles and cyclists that are pulling away (the
    module's rule): straight on at their current heading, accelerating as observed, capped; every other agent
    repeats its most probable mode. Unchanged where none qualifies or the forecasts are not worst case."""
    if not forecasts.worst_case or len(forecasts) == 0:
        return forecasts
    drives = np.isin(forecasts.agent_type, (AgentType.VEHICLE, AgentType.BICYCLE))
    acceleration = observed_acceleration_mps2(scene, forecasts.track_tokens, config.window_s)
    speed_now = forecasts.speed_mps[:, 0, 0]
    pulling = drives & np.isfinite(acceleration) & (acceleration >= config.min_acceleration_mps2)
    pulling &= speed_now < min(config.max_start_speed_mps, config.max_speed_mps)
    if not pulling.any():
        return forecasts
    rows = np.flatnonzero(pulling)
    accel = np.minimum(acceleration[rows], config.max_acceleration_mps2)
    v0 = speed_now[rows]
    t = np.arange(forecasts.num_steps + 1) * dt
    # speed rises linearly to the cap, then stays; distance is its integral
    t_cap = (config.max_speed_mps - v0) / accel  # (E,) > 0
    tt = np.minimum(t[None, :], t_cap[:, None])
    distance = v0[:, None] * tt + 0.5 * accel[:, None] * tt**2 + config.max_speed_mps * (t[None, :] - tt)
    speed = np.minimum(v0[:, None] + accel[:, None] * t[None, :], config.max_speed_mps)
    now = forecasts.pose[rows, 0, 0]  # (E, 3)
    unit = np.stack([np.cos(now[:, 2]), np.sin(now[:, 2])], -1)
    xy = now[:, None, :2] + distance[..., None] * unit[:, None, :]
    pose = np.concatenate([xy, np.repeat(now[:, None, 2:3], len(t), axis=1)], -1)
    return with_hypothesis_mode(forecasts, rows, pose, speed)
