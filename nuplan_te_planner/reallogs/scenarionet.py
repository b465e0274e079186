"""ScenarioNet's ScenarioDescription (the format ScenarioNet converts nuPlan, Waymo, nuScenes, Argoverse 2 and Lyft
into) -> :class:`~.log.RecordedLog`.

A description is one pickled dict: ``id, version, length, metadata, tracks, dynamic_map_states, map_features``; every
per-step array has ``length`` steps at ``metadata.sample_rate`` (0.1 s). Files are read with the allow-list
unpickler (:mod:`.safe_pickle`). A ScenarioNet database folder (``dataset_summary.pkl`` and ``dataset_mapping.pkl``)
names its files through the mapping; a plain folder is searched for ``*.pkl`` files.

Quirks handled (measured on the converters' output):

* invalid steps are zero-filled: tracks are masked with ``state.valid``;
* nuScenes: the ego's pose is its **rear axle** and its box has length and width swapped; lane polylines carry yaw
  (not z) in their third column (only x, y are read anyway); no connectivity (rebuilt from geometry); polygons for
  lanes but not for connectors (a lane without a polygon there is a connector);
* Waymo: connectivity in ``entry_lanes`` / ``exit_lanes`` (integer ids of string keys), same-direction neighbours,
  per-point half widths, ``interpolating`` lanes (inside intersections), traffic lights per lane in
  ``dynamic_map_states``;
* speed limits in ``speed_limit_kmh`` or ``speed_limit_mph``.
"""

from __future__ import annotations

import os
from typing import Dict, List, Mapping, Optional, Tuple

import numpy as np

from nuplan_te_planner.reallogs.lane_graph import LaneRecord, MapExtras, build_map
from nuplan_te_planner.reallogs.log import (
    DT_S,
    NUSCENES_EGO_REAR_AXLE_TO_CENTER_M,
    LogImportError,
    RecordedLog,
    agent_type_of,
    tracks_history,
)
from nuplan_te_planner.reallogs.safe_pickle import RefusedPickleError, load_pickle
from nuplan_te_planner.scene import TrafficLightStatus

SUMMARY_FILE = "dataset_summary.pkl"
MAPPING_FILE = "dataset_mapping.pkl"

#: Waymo / ScenarioNet light states -> the core's (arrows count as the light of their lane)
LIGHT_STATES = {
    "LANE_STATE_STOP": TrafficLightStatus.RED,
    "LANE_STATE_ARROW_STOP": TrafficLightStatus.RED,
    "LANE_STATE_FLASHING_STOP": TrafficLightStatus.RED,
    "LANE_STATE_CAUTION": TrafficLightStatus.YELLOW,
    "LANE_STATE_ARROW_CAUTION": TrafficLightStatus.YELLOW,
    "LANE_STATE_FLASHING_CAUTION": TrafficLightStatus.YELLOW,
    "LANE_STATE_GO": TrafficLightStatus.GREEN,
    "LANE_STATE_ARROW_GO": TrafficLightStatus.GREEN,
    "TRAFFIC_LIGHT_RED": TrafficLightStatus.RED,
    "TRAFFIC_LIGHT_YELLOW": TrafficLightStatus.YELLOW,
    "TRAFFIC_LIGHT_GREEN": TrafficLightStatus.GREEN,
}


def database_files(folder: str) -> List[str]:
    """The description files of a ScenarioNet database folder, in the summary's order (paths through the mapping)."""
    summary = load_pickle(os.path.join(folder, SUMMARY_FILE))
    mapping = load_pickle(os.path.join(folder, MAPPING_FILE))
    if not isinstance(summary, Mapping) or not isinstance(mapping, Mapping):
        raise LogImportError(f"{folder}: {SUMMARY_FILE} and {MAPPING_FILE} must hold dicts")
    out = []
    for name in summary:
        sub = mapping.get(name, "")
        out.append(os.path.normpath(os.path.join(folder, str(sub), str(name))))
    return out


def _array(value: object, name: str, path: str, dtype=np.float64) -> np.ndarray:
    try:
        return np.asarray(value, dtype=dtype)
    except (TypeError, ValueError) as error:
        raise LogImportError(f"{path}: {name} is not numeric ({error})") from error


def _require(mapping: object, key: str, path: str, what: str) -> object:
    if not isinstance(mapping, Mapping) or key not in mapping:
        raise LogImportError(f"{path}: {what} has no {key!r}")
    return mapping[key]


def load_description(path: str) -> dict:
    """The description dict of ``path`` (allow-list unpickling; errors name the file)."""
    try:
        data = load_pickle(path)
    except RefusedPickleError as error:
        raise LogImportError(str(error)) from error
    except (OSError, ValueError) as error:
        raise LogImportError(f"{path}: {error}") from error
    if not isinstance(data, Mapping):
        raise LogImportError(f"{path}: a ScenarioDescription is a dict, got {type(data).__name__}")
    for key in ("tracks", "map_features", "metadata"):
        _require(data, key, path, "the description")
    return dict(data)


def import_scenario_description(path: str) -> RecordedLog:
    """One ScenarioDescription file as a :class:`RecordedLog`.

    :raises LogImportError: unreadable, refused (a class outside the allow-list) or inconsistent.
    """
    data = load_description(path)
    metadata = data["metadata"]
    dataset = str(metadata.get("dataset", "scenarionet")).lower()
    rate = float(metadata.get("sample_rate", DT_S) or DT_S)
    if abs(rate - DT_S) > 1e-3:
        raise LogImportError(f"{path}: sample rate {rate} s; only {DT_S} s logs are supported")
    tracks = data["tracks"]
    if not isinstance(tracks, Mapping) or not tracks:
        raise LogImportError(f"{path}: the description has no tracks")
    length = int(data.get("length") or 0)
    sdc = str(metadata.get("sdc_id")) if metadata.get("sdc_id") is not None else None
    tokens, types, observed, pose, velocity, size = [], [], [], [], [], []
    for track_id, track in tracks.items():
        state = _require(track, "state", path, f"track {track_id}")
        position = _array(_require(state, "position", path, f"track {track_id}"), "position", path)
        if position.ndim != 2 or position.shape[1] < 2:
            raise LogImportError(f"{path}: track {track_id} position has shape {position.shape}")
        t = len(position)
        length = length or t
        if t != length:
            raise LogImportError(f"{path}: track {track_id} has {t} steps, the description {length}")
        heading = _array(state.get("heading", np.zeros(t)), "heading", path).reshape(-1)[:t]
        vel = _array(state.get("velocity", np.zeros((t, 2))), "velocity", path).reshape(t, -1)[:, :2]
        valid = _array(state.get("valid", np.ones(t)), "valid", path, dtype=np.float64).reshape(-1)[:t] > 0.5
        box_l = _array(state.get("length", np.full(t, 4.5)), "length", path).reshape(t, -1)[:, 0]
        box_w = _array(state.get("width", np.full(t, 2.0)), "width", path).reshape(t, -1)[:, 0]
        xy = position[:, :2].copy()
        h = heading.copy()
        if dataset == "nuscenes" and str(track_id) == sdc:
            box_l, box_w = np.maximum(box_l, box_w), np.minimum(box_l, box_w)  # the ego box is stored swapped
            # the ego pose is the rear axle: move it to the box centre like every other track
            xy = xy + NUSCENES_EGO_REAR_AXLE_TO_CENTER_M * np.stack([np.cos(h), np.sin(h)], 1)
        tokens.append(str(track_id))
        types.append(int(agent_type_of(str(track.get("type", "")))))
        observed.append(valid)
        pose.append(np.concatenate([xy, h[:, None]], 1))
        velocity.append(vel)
        size.append(np.stack([box_l, box_w], 1))
    history = tracks_history(
        tokens,
        np.array(types),
        np.stack(observed, 1),
        np.stack(pose, 1),
        np.stack(velocity, 1),
        np.stack(size, 1),
    )
    scenario_map, notes, light_lane_ids = _map(data["map_features"], dataset, path, data.get("dynamic_map_states"))
    lights = _lights(data.get("dynamic_map_states"), length, set(scenario_map.lanes.ids), path)
    if sdc is not None and sdc not in history.track_tokens:
        raise LogImportError(f"{path}: metadata.sdc_id {sdc!r} is not a track")
    return RecordedLog(
        source=dataset,
        path=os.path.abspath(path),
        log_id=str(data.get("id", metadata.get("scenario_id", os.path.basename(path)))),
        time_s=np.arange(length) * DT_S,
        tracks=history,
        map=scenario_map,
        lights=lights,
        sdc_track=sdc,
        notes=tuple(notes),
    )


def _ids(values: object) -> Optional[Tuple[str, ...]]:
    if values is None:
        return None
    return tuple(str(v) for v in np.asarray(values, dtype=object).reshape(-1).tolist())


def _speed_limit(feature: Mapping) -> float:
    if feature.get("speed_limit_kmh") is not None:
        return float(feature["speed_limit_kmh"]) / 3.6
    if feature.get("speed_limit_mph") is not None:
        return float(feature["speed_limit_mph"]) * 0.44704
    return float("nan")


def _map(features: object, dataset: str, path: str, dynamic: object):
    if not isinstance(features, Mapping):
        raise LogImportError(f"{path}: map_features must be a dict")
    records: List[LaneRecord] = []
    extras = MapExtras()
    lanes = {k: f for k, f in features.items() if isinstance(f, Mapping) and str(f.get("type", "")).startswith("LANE")}
    any_polygon = any("polygon" in f for f in lanes.values())
    any_connectivity = any("exit_lanes" in f or "entry_lanes" in f for f in lanes.values())
    for lane_id, feature in lanes.items():
        polyline = _array(feature.get("polyline", []), "polyline", path)
        if polyline.ndim != 2 or polyline.shape[0] < 2:
            continue
        polygon = feature.get("polygon")
        widths = feature.get("width")
        half_widths = None
        if widths is not None:
            w = _array(widths, "width", path)
            if w.ndim == 2 and w.shape == (len(polyline), 2):
                half_widths = w
        neighbors = None
        if "left_neighbor" in feature or "right_neighbor" in feature:
            neighbors = tuple(
                str(n.get("feature_id"))
                for side in ("left_neighbor", "right_neighbor")
                for n in (feature.get(side) or [])
                if isinstance(n, Mapping)
            )
        connector: Optional[bool] = None
        if "interpolating" in feature:
            connector = bool(feature["interpolating"])
        elif any_polygon:
            connector = polygon is None  # nuScenes: lanes have polygons, lane connectors do not
        records.append(
            LaneRecord(
                lane_id=str(lane_id),
                centerline=polyline[:, :2],
                polygon=_array(polygon, "polygon", path)[:, :2] if polygon is not None else None,
                half_widths_m=half_widths,
                successors=_ids(feature.get("exit_lanes")) if any_connectivity else None,
                predecessors=_ids(feature.get("entry_lanes")) if any_connectivity else None,
                neighbors=neighbors,
                speed_limit_mps=_speed_limit(feature),
                is_connector=connector,
            )
        )
    for feature in features.values():
        if not isinstance(feature, Mapping):
            continue
        kind = str(feature.get("type", ""))
        if kind == "CROSSWALK" and feature.get("polygon") is not None:
            extras.crosswalks.append(_array(feature["polygon"], "polygon", path)[:, :2])
        elif kind in ("DRIVEWAY", "PARKING_LOT") and feature.get("polygon") is not None:
            extras.carparks.append(_array(feature["polygon"], "polygon", path)[:, :2])
    if isinstance(dynamic, Mapping):
        for state in dynamic.values():
            if isinstance(state, Mapping) and state.get("lane") is not None:
                extras.light_lanes.append(str(state["lane"]))
    if not records:
        raise LogImportError(f"{path}: the description has no lanes")
    try:
        scenario_map, notes = build_map(records, extras)
    except ValueError as error:
        raise LogImportError(f"{path}: {error}") from error
    return scenario_map, notes, extras.light_lanes


def _lights(dynamic: object, length: int, lane_ids: set, path: str) -> Dict[str, np.ndarray]:
    out: Dict[str, np.ndarray] = {}
    if not isinstance(dynamic, Mapping):
        return out
    for state in dynamic.values():
        if not isinstance(state, Mapping):
            continue
        lane = state.get("lane")
        inner = state.get("state")
        if lane is None or str(lane) not in lane_ids or not isinstance(inner, Mapping):
            continue
        raw = np.asarray(inner.get("object_state", []), dtype=object).reshape(-1)
        values = np.array([int(LIGHT_STATES.get(str(s), TrafficLightStatus.UNKNOWN)) for s in raw[:length]])
        if len(values) < length:
            values = np.concatenate([values, np.full(length - len(values), int(TrafficLightStatus.UNKNOWN))])
        out[str(lane)] = values.astype(np.int64)
    return out
