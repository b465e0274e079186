"""A small traffic model on paths: IDM car following, red lights, gap acceptance at conflicts, scheduled stops.

Every moving actor follows a fixed path (a polyline: the centre lines of its lanes, or a lane-change blend, or a
pedestrian's line across a crosswalk) by its arc length ``s`` [m] of the box centre; the model integrates speed with
the Intelligent Driver Model at 0.1 s, all actors at once:

* **Leaders**: every other actor whose centre lies within ``(w_i + w_j) / 2 + margin`` of the path ahead (projected
  onto a window of the path), and the actor's own stop obstacles;
* **Red lights**: a path that enters a lane connector with a light stops at its entry while the light is red, or
  yellow and the actor can still stop at ``comfortable_deceleration``;
* **Conflicts**: where two paths cross, the actor with the lower ``priority`` yields (treats the crossing as an
  obstacle ``conflict_margin_m`` before it) while the other is expected there within ``gap_s`` of its own arrival or
  is inside the crossing; pedestrians have the highest priority;
* **Scheduled stops**: an actor can stand at an arc length until a time (a pick-up, a parked car leaving);
* **Static actors** (``path`` of one point, or speed 0 and ``static=True``) never move.

The same model drives the ego expert when a scenario log is generated and the agents of reactive closed-loop runs
(where the ego is an external actor whose states are given).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import shapely

from nuplan_te_planner.scenarios import geometry
from nuplan_te_planner.scene import AgentType, TrafficLightStatus


@dataclass(frozen=True)
class IDMParameters:
    """IDM and interaction settings (SI units)."""

    max_acceleration_mps2: float = 1.5
    comfortable_deceleration_mps2: float = 2.5
    max_deceleration_mps2: float = 6.0
    time_headway_s: float = 1.2
    min_gap_m: float = 2.0
    exponent: float = 4.0
    corridor_margin_m: float = 0.3
    lookahead_m: float = 80.0
    gap_s: float = 3.0
    conflict_margin_m: float = 1.0
    max_lateral_acceleration_mps2: float = 2.0
    anticipation_s: float = 2.0  # yield to an actor this long before it sets off (a pedestrian at the kerb)
    curve_preview_m: float = 20.0


@dataclass
class Actor:
    """One traffic participant.

    :param path: ``(P, 2)`` polyline its box centre follows (global frame); one point for a static actor.
    :param s0_m: start arc length on the path. :param speed_mps: start speed.
    :param desired_speed_mps: IDM free-road speed.
    :param priority: right of way at conflicts (higher wins; pedestrians use 100).
    :param light_stops: ``(arc length, lane id)`` of the path's entries into light-controlled connectors.
    :param stops: ``(arc length, until time [s])`` scheduled stops.
    :param start_time_s: the actor waits (speed 0) until this time.
    :param reactive: whether it reacts to others (pedestrians and static actors do not).
    :param center_offset_m: the path point is this far behind the box centre (1.46 m for the ego: nuPlan's expert
        drives its rear axle along the lane, as PDM's centre-line planner does).
    :param speed_profile_mps: optional ``(S,)`` desired speed of each step from the simulation's start (a recorded
        agent's logged speed: it drives as it did unless someone is in its way); after ``S`` steps the last value.
    """

    agent_type: AgentType
    path: np.ndarray
    length_m: float = 4.6
    width_m: float = 1.9
    s0_m: float = 0.0
    speed_mps: float = 0.0
    desired_speed_mps: float = 10.0
    priority: int = 0
    light_stops: List[Tuple[float, str]] = field(default_factory=list)
    stops: List[Tuple[float, float]] = field(default_factory=list)
    start_time_s: float = 0.0
    reactive: bool = True
    static: bool = False
    center_offset_m: float = 0.0  # the path is followed by a point this far behind the box centre (the ego's rear axle)
    speed_profile_mps: Optional[np.ndarray] = None  # desired speed per step from the start, then the last one


@dataclass(frozen=True)
class TrafficStates:
    """Simulated states, ``T`` steps x ``A`` actors: box centre pose ``(T, A, 3)``, speed and acceleration ``(T, A)``,
    arc length of the path point ``(T, A)`` and the path point's pose ``(T, A, 3)``."""

    pose: np.ndarray
    reference_pose: np.ndarray
    speed_mps: np.ndarray
    acceleration_mps2: np.ndarray
    s_m: np.ndarray


class PathSet:
    """Padded, evenly resampled paths for vectorised lookups."""

    def __init__(self, paths: Sequence[np.ndarray], spacing_m: float = 1.0) -> None:
        resampled = [geometry.resample(p, spacing_m) if len(p) > 1 else np.repeat(p[:1], 2, axis=0) for p in paths]
        self.spacing_m = spacing_m
        self.count = np.array([len(p) for p in resampled])
        width = int(self.count.max())
        self.xy = np.stack([np.concatenate([p, np.repeat(p[-1:], width - len(p), axis=0)]) for p in resampled])
        seg = np.diff(self.xy, axis=1)
        self.heading = np.arctan2(seg[..., 1], seg[..., 0])
        # a padded or zero-length segment keeps the previous heading
        moving = np.linalg.norm(seg, axis=-1) > 1e-9
        index = np.where(moving, np.arange(seg.shape[1])[None], 0)
        self.heading = np.take_along_axis(self.heading, np.maximum.accumulate(index, axis=1), axis=1)
        self.length = np.array([geometry.arc_length(p)[-1] for p in resampled])
        self.lines = [shapely.LineString(p) for p in resampled]

    def curvature_speed_caps(self, max_lateral_acceleration_mps2: float, preview_m: float = 20.0) -> np.ndarray:
        """``(A, P)`` speed [m/s] at which the path's sharpest curvature within ``preview_m`` ahead gives the lateral
        acceleration bound (inf on straight parts)."""
        turn = np.abs(np.angle(np.exp(1j * np.diff(self.heading, axis=1)))) / self.spacing_m  # (A, P-2) curvature
        curvature = np.concatenate([turn, np.zeros((turn.shape[0], 2))], axis=1)
        window = max(int(preview_m / self.spacing_m), 1)
        padded = np.concatenate([curvature, np.zeros((curvature.shape[0], window))], axis=1)
        ahead = np.max(np.stack([padded[:, k : k + curvature.shape[1]] for k in range(window)]), axis=0)
        return np.sqrt(max_lateral_acceleration_mps2 / np.maximum(ahead, 1e-6))

    def cap_at(self, caps: np.ndarray, s: np.ndarray) -> np.ndarray:
        index = np.clip(np.round(s / self.spacing_m).astype(np.int64), 0, caps.shape[1] - 1)
        return caps[np.arange(len(s)), index]

    def pose_at(self, s: np.ndarray) -> np.ndarray:
        """``(A, 3)`` point and heading of path ``a`` at arc length ``s[a]`` (straight on past its end)."""
        a = np.arange(len(s))
        pos = np.clip(s, 0.0, self.length) / self.spacing_m
        i = np.minimum(np.floor(pos).astype(np.int64), np.maximum(self.count - 2, 0))
        frac = pos - i
        p0 = self.xy[a, i]
        p1 = self.xy[a, np.minimum(i + 1, self.count - 1)]
        # heading interpolated between segment midpoints (piecewise-constant headings make a jerky yaw rate)
        last = self.heading.shape[1] - 1
        seg = np.minimum(i, last)
        other = np.clip(np.where(frac >= 0.5, seg + 1, seg - 1), 0, np.maximum(self.count - 2, 0))
        weight = np.abs(frac - 0.5)
        h0, h1 = self.heading[a, seg], self.heading[a, np.minimum(other, last)]
        heading = h0 + weight * np.angle(np.exp(1j * (h1 - h0)))
        beyond = np.maximum(s - self.length, 0.0)
        xy = p0 + frac[:, None] * (p1 - p0) + beyond[:, None] * np.stack([np.cos(heading), np.sin(heading)], -1)
        return np.concatenate([xy, heading[:, None]], axis=1)

    def project_window(self, points: np.ndarray, s: np.ndarray, behind_m: float, ahead_m: float):
        """Arc length and lateral distance of every point ``(N, 2)`` on every path ``a`` within
        ``[s[a] - behind_m, s[a] + ahead_m]`` -> two ``(A, N)`` arrays (lateral inf where out of the window)."""
        w = int(np.ceil((behind_m + ahead_m) / self.spacing_m)) + 1
        first = np.clip(np.floor((s - behind_m) / self.spacing_m).astype(np.int64), 0, None)
        idx = np.minimum(first[:, None] + np.arange(w)[None], self.count[:, None] - 1)  # (A, W)
        a = np.arange(len(s))[:, None]
        p0 = self.xy[a, idx]  # (A, W, 2)
        p1 = self.xy[a, np.minimum(idx + 1, self.count[:, None] - 1)]
        seg = p1 - p0
        seg_len2 = np.maximum((seg**2).sum(-1), 1e-12)  # (A, W)
        rel = points[None, :, None, :] - p0[:, None]  # (A, N, W, 2)
        frac = np.clip((rel * seg[:, None]).sum(-1) / seg_len2[:, None], 0.0, 1.0)
        diff = rel - frac[..., None] * seg[:, None]
        dist2 = (diff**2).sum(-1)
        valid = (idx + 1 < self.count[:, None])[:, None, :] | (self.count[:, None, None] <= 2)
        dist2 = np.where(valid, dist2, np.inf)
        best = np.argmin(dist2, axis=2)  # (A, N)
        take = lambda arr: np.take_along_axis(arr, best[..., None], axis=2)[..., 0]  # noqa: E731
        s_on = (
            np.take_along_axis(np.broadcast_to(idx[:, None, :], dist2.shape), best[..., None], 2)[..., 0] + take(frac)
        ) * self.spacing_m
        lateral = np.sqrt(take(dist2))
        return s_on, lateral


def conflict_zones(
    paths: PathSet, actors: Sequence[Actor], margin_m: float = 0.5
) -> List[Tuple[int, int, float, float, float]]:
    """``(i, j, s_i_in, s_j_in, s_j_out)`` for moving actors whose paths come within the two half widths plus
    ``margin_m`` of each other ahead of both: where ``i`` enters the shared zone, where ``j`` enters and leaves it.
    Both orders of every pair are listed. Paths already close at both actors' start (the same lane) are left to car
    following."""
    out = []
    moving = [k for k, actor in enumerate(actors) if not actor.static and len(actor.path) > 1]
    for x in range(len(moving)):
        for y in range(len(moving)):
            i, j = moving[x], moving[y]
            if i == j:
                continue
            threshold = (actors[i].width_m + actors[j].width_m) / 2 + margin_m
            pts_i = paths.xy[i, : paths.count[i]]
            pts_j = paths.xy[j, : paths.count[j]]
            close_i = shapely.distance(shapely.points(pts_i), paths.lines[j]) < threshold
            close_j = shapely.distance(shapely.points(pts_j), paths.lines[i]) < threshold
            if not close_i.any() or not close_j.any():
                continue
            s_i = np.arange(len(pts_i)) * paths.spacing_m
            s_j = np.arange(len(pts_j)) * paths.spacing_m
            ahead_i = close_i & (s_i >= actors[i].s0_m)
            if (
                close_i[min(int(actors[i].s0_m / paths.spacing_m), len(close_i) - 1)]
                and close_j[min(int(actors[j].s0_m / paths.spacing_m), len(close_j) - 1)]
            ):
                continue  # same lane now: car following
            if not ahead_i.any():
                continue
            first_j = int(np.argmax(close_j))
            run_end = first_j + int(np.argmin(close_j[first_j:])) if not close_j[first_j:].all() else len(close_j)
            out.append((i, j, float(s_i[np.argmax(ahead_i)]), float(s_j[first_j]), float(s_j[run_end - 1])))
    return out


class TrafficSimulation:
    """Steps the actors of :class:`Actor` forward at ``dt``; one actor may be driven from outside (the ego)."""

    def __init__(
        self,
        actors: Sequence[Actor],
        dt: float = 0.1,
        lights: Optional[Dict[str, np.ndarray]] = None,
        idm: IDMParameters = IDMParameters(),
        external_index: Optional[int] = None,
    ) -> None:
        self.dt = dt
        self.idm = idm
        self.external_index = external_index
        lights = lights or {}
        self.actors = list(actors)
        n = len(self.actors)
        self.paths = PathSet([a.path for a in self.actors])
        self.length = np.array([a.length_m for a in self.actors])
        self.width = np.array([a.width_m for a in self.actors])
        self.desired = np.array([max(a.desired_speed_mps, 0.1) for a in self.actors])
        profiles = [a.speed_profile_mps for a in self.actors]
        self.desired_profile = None  # (A, S) desired speed per step where some actor has a profile
        if any(p is not None and len(p) for p in profiles):
            width = max(len(p) for p in profiles if p is not None)
            table = np.repeat(self.desired[:, None], width, axis=1)
            for k, p in enumerate(profiles):
                if p is not None and len(p):
                    row = np.maximum(np.asarray(p, dtype=np.float64), 0.1)
                    table[k] = np.concatenate([row, np.full(width - len(row), row[-1])])
            self.desired_profile = table
        self.static = np.array([a.static or len(a.path) < 2 for a in self.actors])
        self.reactive = np.array([a.reactive and not a.static for a in self.actors])
        self.start_time = np.array([a.start_time_s for a in self.actors])
        self.priority = np.array([a.priority for a in self.actors])
        self.s = np.array([a.s0_m for a in self.actors], dtype=np.float64)
        self.offset = np.array([a.center_offset_m for a in self.actors], dtype=np.float64)
        self.v = np.where(self.static, 0.0, np.array([a.speed_mps for a in self.actors], dtype=np.float64))
        # red lights: one row per (actor, light stop); states per step looked up from `lights`
        rows = [
            (i, stop_s, lane) for i, a in enumerate(self.actors) for stop_s, lane in a.light_stops if lane in lights
        ]
        self.light_actor = np.array([r[0] for r in rows], dtype=np.int64)
        self.light_s = np.array([r[1] for r in rows], dtype=np.float64)
        self.light_states = np.stack([lights[r[2]] for r in rows]) if rows else np.zeros((0, 1), dtype=np.int64)
        stops = [(i, stop_s, until) for i, a in enumerate(self.actors) for stop_s, until in a.stops]
        self.stop_actor = np.array([r[0] for r in stops], dtype=np.int64)
        self.stop_s = np.array([r[1] for r in stops], dtype=np.float64)
        self.stop_until = np.array([r[2] for r in stops], dtype=np.float64)
        # only a lower-priority actor yields: with one priority for all (recorded logs) there is nothing to find
        zones = [
            z
            for z in (conflict_zones(self.paths, self.actors) if len(np.unique(self.priority)) > 1 else [])
            if self.priority[z[0]] < self.priority[z[1]] and self.reactive[z[0]]
        ]
        self.conflict = np.array([[z[0], z[1]] for z in zones], dtype=np.int64).reshape(-1, 2)
        self.conflict_s = np.array([[z[2], z[3], z[4]] for z in zones], dtype=np.float64).reshape(-1, 3)
        self.speed_cap = self.paths.curvature_speed_caps(self.idm.max_lateral_acceleration_mps2)
        self.step_index = 0
        self.pose = self.paths.pose_at(self.s + self.offset)
        self.present = np.ones(n, dtype=bool)  # an absent actor (not in the scene now) is nobody's leader
        self._n = n

    def set_states(self, indices: np.ndarray, pose: np.ndarray, speed_mps: np.ndarray, present: np.ndarray) -> None:
        """Put actors ``indices`` at ``pose`` ``(k, 3)`` with ``speed_mps`` ``(k,)`` before the next :meth:`step`
        (actors replayed from a log); ``present`` ``(k,)`` False hides an actor from the others."""
        indices = np.asarray(indices, dtype=np.int64)
        if not len(indices):
            return
        self.pose[indices] = pose
        self.v[indices] = speed_mps
        self.present[indices] = present

    def _obstacle_gaps(self, t: float) -> Tuple[np.ndarray, np.ndarray]:
        """Gap [m] to the nearest obstacle ahead and its speed, per actor."""
        p, s, v, length, width = self.idm, self.s + self.offset, self.v, self.length, self.width
        n = self._n
        s_on, lateral = self.paths.project_window(self.pose[:, :2], s, 0.0, p.lookahead_m)
        corridor = lateral <= (width[:, None] + width[None, :]) / 2.0 + p.corridor_margin_m
        np.fill_diagonal(corridor, False)
        candidate = corridor & (s_on > s[:, None] + 0.5 * length[:, None]) & self.present[None, :]
        gap = np.where(candidate, s_on - s[:, None] - 0.5 * (length[:, None] + length[None, :]), np.inf)
        lead_speed = np.where(candidate, v[None, :], 0.0)
        stop_gap = np.full(n, np.inf)
        front = s + 0.5 * length
        if len(self.light_actor):
            k = min(self.step_index, self.light_states.shape[1] - 1)
            state = self.light_states[:, k]
            a = self.light_actor
            ahead = front[a] <= self.light_s + 0.5
            braking = v[a] ** 2 / (2 * p.comfortable_deceleration_mps2)
            stopping = (state == TrafficLightStatus.RED) | (
                (state == TrafficLightStatus.YELLOW) & (braking < self.light_s - front[a])
            )
            hit = ahead & stopping
            np.minimum.at(stop_gap, a[hit], (self.light_s - front[a])[hit] + p.min_gap_m)
        if len(self.stop_actor):
            a = self.stop_actor
            hit = (t < self.stop_until) & (s[a] <= self.stop_s + 0.1)
            np.minimum.at(stop_gap, a[hit], (self.stop_s - s[a])[hit] + p.min_gap_m)
        if len(self.conflict):
            me, other = self.conflict[:, 0], self.conflict[:, 1]
            s_me, s_other_in, s_other_out = self.conflict_s[:, 0], self.conflict_s[:, 1], self.conflict_s[:, 2]
            other_front = s[other] + 0.5 * length[other]
            other_rear = s[other] - 0.5 * length[other]
            pending = (
                (front[me] <= s_me + 0.5)
                & (other_rear <= s_other_out)
                & (t >= self.start_time[other] - p.anticipation_s)
            )
            t_me = np.maximum(s_me - front[me], 0.0) / np.maximum(v[me], 1.0)
            t_other = np.where(other_front < s_other_in, (s_other_in - other_front) / np.maximum(v[other], 0.5), 0.0)
            hit = pending & (t_other < t_me + p.gap_s)
            np.minimum.at(stop_gap, me[hit], (s_me - front[me] - p.conflict_margin_m)[hit] + p.min_gap_m)
        gaps = np.concatenate([gap, stop_gap[:, None]], axis=1)
        speeds = np.concatenate([lead_speed, np.zeros((n, 1))], axis=1)
        nearest = np.argmin(gaps, axis=1)
        rows = np.arange(n)
        return gaps[rows, nearest], speeds[rows, nearest]

    def step(
        self, external_pose: Optional[np.ndarray] = None, external_speed: Optional[float] = None
    ) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Advance one step; returns the new (pose ``(A, 3)``, speed ``(A,)``, acceleration ``(A,)``).

        ``external_pose`` / ``external_speed`` set the externally driven actor's state *before* the others react.
        """
        p, dt = self.idm, self.dt
        t = self.step_index * dt
        if self.external_index is not None and external_pose is not None:
            self.pose[self.external_index] = external_pose
            self.v[self.external_index] = float(external_speed or 0.0)
        gap, lead_speed = self._obstacle_gaps(t)
        v = self.v
        dv = v - lead_speed
        s_star = p.min_gap_m + np.maximum(
            0.0,
            v * p.time_headway_s + v * dv / (2 * np.sqrt(p.max_acceleration_mps2 * p.comfortable_deceleration_mps2)),
        )
        interaction = np.where(np.isfinite(gap), (s_star / np.maximum(gap, 0.1)) ** 2, 0.0)
        wanted = self.desired
        if self.desired_profile is not None:
            wanted = self.desired_profile[:, min(self.step_index, self.desired_profile.shape[1] - 1)]
        desired = np.minimum(wanted, self.paths.cap_at(self.speed_cap, self.s + self.offset))
        a = p.max_acceleration_mps2 * (1.0 - (v / np.maximum(desired, 0.1)) ** p.exponent - interaction)
        a = np.clip(a, -p.max_deceleration_mps2, p.max_acceleration_mps2)
        waiting = t < self.start_time
        walking = ~self.reactive & ~self.static & ~waiting
        v_next = np.where(walking, self.desired, np.maximum(v + a * dt, 0.0))
        v_next = np.where(self.static | waiting, 0.0, v_next)
        accel = (v_next - v) / dt
        self.s = self.s + 0.5 * (v + v_next) * dt
        self.v = v_next
        self.step_index += 1
        self.pose = self.paths.pose_at(self.s + self.offset)
        if self.external_index is not None:
            self.v[self.external_index] = v[self.external_index]
        return self.pose.copy(), self.v.copy(), accel


def simulate(
    actors: Sequence[Actor],
    steps: int,
    dt: float = 0.1,
    lights: Optional[Dict[str, np.ndarray]] = None,
    idm: IDMParameters = IDMParameters(),
) -> TrafficStates:
    """Simulate ``steps`` steps after the initial state (``steps + 1`` states) with nobody driven from outside."""
    sim = TrafficSimulation(actors, dt, lights, idm)
    n = len(sim.actors)
    pose = np.zeros((steps + 1, n, 3))
    speed = np.zeros((steps + 1, n))
    accel = np.zeros((steps + 1, n))
    arc = np.zeros((steps + 1, n))
    pose[0], speed[0], arc[0] = sim.pose, sim.v, sim.s
    for k in range(steps):
        pose[k + 1], speed[k + 1], accel[k] = sim.step()
        arc[k + 1] = sim.s
    accel[steps] = accel[steps - 1] if steps else 0.0
    reference = np.stack([sim.paths.pose_at(arc[k]) for k in range(steps + 1)])
    return TrafficStates(pose, reference, speed, accel, arc)
