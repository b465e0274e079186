"""Scene -> GameFormer-Planner's input tensors, in the ego frame at the rear axle.

This follows GameFormer-Planner's ``observation_adapter`` / ``data_process.py`` (which use the devkit's
``agents_preprocessing`` and ``vector_builder_utils``), vectorised with numpy:

* **Ego** ``(21, 7)``: the last 21 rear-axle states; poses relative to the current one, body-frame velocity and
  acceleration copied as they are.
* **Neighbours** ``(20, 21, 11)``: vehicles, pedestrians and bicycles present now. Missing past steps are filled with
  the next later observed state (the devkit's reverse padding). Poses and velocities are turned into the ego frame;
  yaw rate is the devkit's Savitzky-Golay (window 3) derivative of the unwrapped heading, whose two end points are
  plain differences *not divided by dt* (a devkit quirk, kept for checkpoint compatibility). Agents are sorted by
  current distance; the 20 nearest are taken and, among them, those more than 6 m behind the ego (x < -6) are
  skipped, so fewer than 20 rows may be filled even when more agents exist (as in GameFormer-Planner).
* **Map**: the 40 lanes, 10 route lanes and 5 crosswalks whose nearest point is closest to the ego, each resampled to
  50 / 50 / 30 points by index-linear interpolation (``torch.nn.functional.interpolate(mode='linear',
  align_corners=True)``), with the heading of each segment (the last point repeats the previous heading). Lanes carry
  their traffic light one-hot. The devkit's encoding used by GameFormer-Planner only ever writes green and red, so a
  yellow light is encoded as unknown unless ``yellow_as_unknown=False``.

All-zero rows are padding. Coordinates are computed in float64 and stored as float32; GameFormer-Planner rounds the
global map coordinates to float32 before interpolating (a few centimetres at nuPlan's UTM magnitudes), which is the
only numerical difference.

The Scene's producer does the radius query (GameFormer-Planner asks the map for objects within 60 m of the rear axle);
this module ranks and caps what the scene holds.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Sequence, Tuple

import numpy as np
import torch

from nuplan_te_planner.angles import feature_heading
from nuplan_te_planner.features.layout import INPUT_NAMES, EgoFeature, LaneFeature, NeighborFeature
from nuplan_te_planner.scene import AgentType, PolylineSet, Scene, TrafficLightStatus


@dataclass(frozen=True)
class FeatureConfig:
    """GameFormer-Planner's nuPlan feature settings."""

    past_steps: int = 21
    num_neighbors: int = 20
    max_behind_m: float = 6.0
    max_lanes: int = 40
    lane_points: int = 50
    max_route_lanes: int = 10
    route_lane_points: int = 50
    max_crosswalks: int = 5
    crosswalk_points: int = 30
    query_radius_m: float = 60.0  # used by Scene producers for their map query
    yellow_as_unknown: bool = True


@dataclass(frozen=True)
class GameFormerFeatures:
    """The model inputs of one scene (numpy float32) and where each neighbour row came from.

    :param arrays: the five input arrays, keyed as in :data:`INPUT_NAMES`.
    :param neighbor_index: ``(20,)`` index into ``scene.agents`` of each neighbour row, -1 for padding.
    :param neighbor_tokens: track token of each filled row, in row order.
    """

    arrays: Dict[str, np.ndarray]
    neighbor_index: np.ndarray
    neighbor_tokens: Tuple[str, ...] = field(default=())

    def tensors(self, device: str = "cpu") -> Dict[str, torch.Tensor]:
        """The inputs with a batch axis of 1, as the model takes them."""
        return {k: torch.from_numpy(self.arrays[k]).unsqueeze(0).to(device) for k in INPUT_NAMES}


def collate(features: Sequence[GameFormerFeatures], device: str = "cpu") -> Dict[str, torch.Tensor]:
    """Stack several scenes' features into one batch."""
    if not features:
        raise ValueError("collate needs at least one scene")
    return {k: torch.from_numpy(np.stack([f.arrays[k] for f in features])).to(device) for k in INPUT_NAMES}


def to_ego_frame(xy: np.ndarray, anchor: np.ndarray) -> np.ndarray:
    """Global ``(..., 2)`` points into the frame of ``anchor`` = (x, y, heading)."""
    c, s = np.cos(anchor[2]), np.sin(anchor[2])
    dx, dy = xy[..., 0] - anchor[0], xy[..., 1] - anchor[1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy], axis=-1)


def rotate_to_ego_frame(vectors: np.ndarray, heading: float) -> np.ndarray:
    """Global ``(..., 2)`` vectors (velocities) into a frame rotated by ``heading``."""
    c, s = np.cos(heading), np.sin(heading)
    return np.stack([c * vectors[..., 0] + s * vectors[..., 1], -s * vectors[..., 0] + c * vectors[..., 1]], axis=-1)


def _last_steps(array: np.ndarray, steps: int) -> np.ndarray:
    """The last ``steps`` entries of the time axis 0, front-padded by repeating the oldest one."""
    if len(array) >= steps:
        return array[len(array) - steps :]
    return np.concatenate([np.repeat(array[:1], steps - len(array), axis=0), array], axis=0)


def savgol_yaw_rate(heading: np.ndarray, time_s: np.ndarray) -> np.ndarray:
    """The devkit's ``compute_yaw_rate_from_state_tensors``: ``(T, A)`` headings -> ``(T, A)`` yaw rates.

    Unwraps along time, then the window-3 Savitzky-Golay first derivative with the mean time step; the first and the
    last entries are plain differences (not divided by the time step), as in ``_torch_savgol_filter``.
    """
    t = len(time_s)
    if t < 3:
        return np.zeros_like(heading)
    dt = float(np.mean(np.diff(time_s)))
    unwrapped = np.unwrap(heading, axis=0)
    rate = np.empty_like(unwrapped)
    rate[1:-1] = (unwrapped[2:] - unwrapped[:-2]) / (2.0 * dt)
    rate[0] = unwrapped[1] - unwrapped[0]
    rate[-1] = unwrapped[-1] - unwrapped[-2]
    return rate


def resample_polylines(polylines: PolylineSet, points: int) -> np.ndarray:
    """``E`` polylines -> ``(E, points, 2)`` by index-linear interpolation with aligned end points."""
    e = len(polylines)
    if e == 0:
        return np.zeros((0, points, 2))
    n = polylines.lengths.astype(np.float64)  # (E,)
    position = np.arange(points)[None, :] * ((n - 1.0) / max(points - 1, 1))[:, None]  # (E, points)
    lower = np.minimum(np.floor(position).astype(np.int64), np.maximum(n.astype(np.int64) - 2, 0)[:, None])
    frac = position - lower
    upper = np.minimum(lower + 1, (n.astype(np.int64) - 1)[:, None])
    base = polylines.starts[:-1, None]
    p0 = polylines.points_xy[base + lower]
    p1 = polylines.points_xy[base + upper]
    return p0 + frac[..., None] * (p1 - p0)


def polyline_headings(local_xy: np.ndarray) -> np.ndarray:
    """``(E, P, 2)`` -> ``(E, P)`` heading of each segment; the last point repeats the one before."""
    d = np.diff(local_xy, axis=1)
    heading = feature_heading(np.arctan2(d[..., 1], d[..., 0]))
    return np.concatenate([heading, heading[:, -1:]], axis=1)


def _nearest_first(polylines: PolylineSet, point_xy: np.ndarray, limit: int) -> np.ndarray:
    return np.argsort(polylines.min_distance_to(point_xy), kind="stable")[:limit]


def _polyline_layer(
    polylines: PolylineSet, anchor: np.ndarray, limit: int, points: int
) -> Tuple[np.ndarray, np.ndarray]:
    """Nearest ``limit`` elements as ``(limit, points, 3)`` (x, y, heading in the ego frame) and their indices."""
    chosen = _nearest_first(polylines, anchor[:2], limit)
    out = np.zeros((limit, points, 3), dtype=np.float32)
    if len(chosen):
        local = to_ego_frame(resample_polylines(polylines.subset(chosen), points), anchor).astype(np.float32)
        out[: len(chosen), :, :2] = local
        out[: len(chosen), :, 2] = polyline_headings(local)
    return out, chosen


class FeatureBuilder:
    """Builds :class:`GameFormerFeatures` from a :class:`Scene`."""

    def __init__(self, config: FeatureConfig = FeatureConfig()) -> None:
        self.config = config

    def build(self, scene: Scene) -> GameFormerFeatures:
        anchor = scene.ego.current_pose
        ego = self._ego(scene, anchor)
        neighbors, neighbor_index = self._neighbors(scene, anchor)
        lanes, route, crosswalks = self._map(scene, anchor)
        arrays = {
            "ego_agent_past": ego,
            "neighbor_agents_past": neighbors,
            "map_lanes": lanes,
            "map_crosswalks": crosswalks,
            "route_lanes": route,
        }
        tokens = tuple(scene.agents.track_tokens[i] for i in neighbor_index if i >= 0)
        return GameFormerFeatures(arrays, neighbor_index, tokens)

    def _ego(self, scene: Scene, anchor: np.ndarray) -> np.ndarray:
        steps = self.config.past_steps
        pose = _last_steps(scene.ego.pose, steps)
        out = np.zeros((steps, len(EgoFeature)), dtype=np.float32)
        out[:, EgoFeature.X : EgoFeature.Y + 1] = to_ego_frame(pose[:, :2], anchor)
        out[:, EgoFeature.HEADING] = feature_heading(pose[:, 2] - anchor[2])
        out[:, EgoFeature.VX : EgoFeature.VY + 1] = _last_steps(scene.ego.velocity_body, steps)
        out[:, EgoFeature.AX : EgoFeature.AY + 1] = _last_steps(scene.ego.acceleration_body, steps)
        return out

    def _neighbors(self, scene: Scene, anchor: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        cfg = self.config
        steps = cfg.past_steps
        out = np.zeros((cfg.num_neighbors, steps, len(NeighborFeature)), dtype=np.float32)
        index = np.full(cfg.num_neighbors, -1, dtype=np.int64)
        agents = scene.agents
        movable = np.isin(agents.agent_type, [AgentType.VEHICLE, AgentType.PEDESTRIAN, AgentType.BICYCLE])
        present = np.flatnonzero(agents.observed[-1] & movable)
        if present.size == 0:
            return out, index

        observed = _last_steps(agents.observed[:, present], steps)  # (T, A)
        observed[-1] = True
        # Reverse padding: each missing step takes the next later observed step's state.
        t = np.arange(steps)[:, None]
        source = np.minimum.accumulate(np.where(observed, t, steps)[::-1], axis=0)[::-1]  # (T, A)
        cols = np.arange(present.size)[None, :]

        def history(values: np.ndarray) -> np.ndarray:
            return _last_steps(values[:, present], steps)[source, cols]

        pose, velocity, size = history(agents.pose), history(agents.velocity), history(agents.size)
        time_s = _last_steps(scene.ego.time_s, steps)
        if len(scene.ego.time_s) < steps:  # padded history: keep the time axis increasing for the derivative
            time_s = scene.ego.time_s[-1] + 0.1 * (np.arange(steps) - (steps - 1))

        local_xy = to_ego_frame(pose[..., :2], anchor)  # (T, A, 2)
        local_heading = feature_heading(pose[..., 2] - anchor[2])

        distance = np.linalg.norm(local_xy[-1], axis=-1)
        nearest = np.argsort(distance, kind="stable")[: cfg.num_neighbors]
        chosen = nearest[local_xy[-1, nearest, 0] >= -cfg.max_behind_m]
        rows = np.arange(len(chosen))

        out[rows, :, NeighborFeature.X : NeighborFeature.Y + 1] = local_xy[:, chosen].transpose(1, 0, 2)
        out[rows, :, NeighborFeature.HEADING] = local_heading[:, chosen].T
        out[rows, :, NeighborFeature.VX : NeighborFeature.VY + 1] = rotate_to_ego_frame(
            velocity[:, chosen], anchor[2]
        ).transpose(1, 0, 2)
        out[rows, :, NeighborFeature.YAW_RATE] = savgol_yaw_rate(local_heading[:, chosen], time_s).T
        out[rows, :, NeighborFeature.LENGTH] = size[:, chosen, 0].T
        out[rows, :, NeighborFeature.WIDTH] = size[:, chosen, 1].T
        kind = agents.agent_type[present[chosen]]
        one_hot = np.stack(
            [
                kind == AgentType.VEHICLE,
                kind == AgentType.PEDESTRIAN,
                (kind != AgentType.VEHICLE) & (kind != AgentType.PEDESTRIAN),
            ],
            axis=-1,
        )
        out[rows, :, NeighborFeature.VEHICLE :] = one_hot[:, None, :]
        index[rows] = present[chosen]
        return out, index

    def _map(self, scene: Scene, anchor: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        cfg = self.config
        lanes = scene.map.lanes
        lane_xyh, chosen = _polyline_layer(lanes.centerlines, anchor, cfg.max_lanes, cfg.lane_points)
        lane_out = np.zeros((cfg.max_lanes, cfg.lane_points, len(LaneFeature)), dtype=np.float32)
        lane_out[..., :3] = lane_xyh
        if len(chosen):
            lights = lanes.traffic_light[chosen].copy()
            if cfg.yellow_as_unknown:
                lights[lights == TrafficLightStatus.YELLOW] = TrafficLightStatus.UNKNOWN
            one_hot = np.eye(len(TrafficLightStatus), dtype=np.float32)[lights]  # (E, 4) in GREEN..UNKNOWN order
            lane_out[: len(chosen), :, LaneFeature.GREEN :] = one_hot[:, None, :]

        route_indices = np.flatnonzero(lanes.on_route)
        route_set = lanes.centerlines.subset(route_indices) if route_indices.size else PolylineSet.empty()
        route_out, _ = _polyline_layer(route_set, anchor, cfg.max_route_lanes, cfg.route_lane_points)
        crosswalk_out, _ = _polyline_layer(scene.map.crosswalks, anchor, cfg.max_crosswalks, cfg.crosswalk_points)
        return lane_out, route_out, crosswalk_out


def build_features(scenes: Sequence[Scene], config: FeatureConfig = FeatureConfig()) -> List[GameFormerFeatures]:
    """Features of several scenes (stack them with :func:`collate`)."""
    builder = FeatureBuilder(config)
    return [builder.build(s) for s in scenes]
