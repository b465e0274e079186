"""CommonRoad XML scenarios (2018a, 2018b, 2020a) -> :class:`~.log.RecordedLog`.

Read with ``defusedxml`` (no entity expansion, no external entities). What is read:

* ``lanelet``: the centre line is the mean of ``leftBound`` and ``rightBound`` (resampled to a common count), the
  polygon is left bound forward + right bound backward; ``successor`` / ``predecessor`` refs; same-direction
  ``adjacentLeft`` / ``adjacentRight`` refs are the lane's neighbours (one roadblock); ``speedLimit`` (2018a) or the
  speed-limit traffic sign (``R2-1`` / ``274``, 2020a) [m/s]; ``stopLine`` with its ``trafficLightRef``;
* ``intersection`` (2020a): the successors of its incoming lanelets are connectors;
* ``obstacle`` (2018a/b, role dynamic or static) and ``dynamicObstacle`` / ``staticObstacle`` (2020a): a rectangle
  shape, ``initialState`` and ``trajectory`` states with position (box centre), orientation, velocity (along the
  orientation) and time (seconds in 2018a, integer steps in 2018b / 2020a);
* ``trafficLight`` (2020a): its ``cycle`` (durations in steps, ``timeOffset``) gives the light state of every lanelet
  that refers to it; the state is put on the lanelets' successors (the connectors it controls).

The ``planningProblem``'s ego is not logged: any logged vehicle may act as the ego (:mod:`.scenarios`).
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ElementTree
from typing import Dict, List, Optional, Tuple

import numpy as np
from defusedxml import DefusedXmlException
from defusedxml.ElementTree import parse as safe_parse

from nuplan_te_planner.reallogs.lane_graph import LaneRecord, MapExtras, build_map, clean_polyline
from nuplan_te_planner.reallogs.log import DT_S, LogImportError, RecordedLog, agent_type_of, tracks_history
from nuplan_te_planner.scene import AgentType, TrafficLightStatus

SUPPORTED_VERSIONS = ("2018a", "2018b", "2020a")
SPEED_LIMIT_SIGNS = ("R2-1", "274", "274.1")  # US and German speed-limit sign ids
COLORS = {
    "red": TrafficLightStatus.RED,
    "redYellow": TrafficLightStatus.RED,
    "yellow": TrafficLightStatus.YELLOW,
    "green": TrafficLightStatus.GREEN,
    "inactive": TrafficLightStatus.UNKNOWN,
}


def _float(element: Optional[ElementTree.Element], path: str, what: str) -> float:
    if element is None or element.text is None:
        raise LogImportError(f"{path}: {what} is missing")
    try:
        return float(element.text)
    except ValueError as error:
        raise LogImportError(f"{path}: {what} is not a number ({element.text!r})") from error


def _exact(element: Optional[ElementTree.Element], path: str, what: str) -> float:
    """A state value: ``<exact>`` or the middle of ``<intervalStart>`` / ``<intervalEnd>``."""
    if element is None:
        raise LogImportError(f"{path}: {what} is missing")
    exact = element.find("exact")
    if exact is not None:
        return _float(exact, path, what)
    lo, hi = element.find("intervalStart"), element.find("intervalEnd")
    if lo is not None and hi is not None:
        return 0.5 * (_float(lo, path, what) + _float(hi, path, what))
    return _float(element, path, what)


def _points(bound: Optional[ElementTree.Element], path: str, what: str) -> np.ndarray:
    if bound is None:
        raise LogImportError(f"{path}: {what} is missing")
    pts = [(_float(p.find("x"), path, what), _float(p.find("y"), path, what)) for p in bound.findall("point")]
    return np.array(pts, dtype=np.float64).reshape(-1, 2)


def parse(path: str) -> ElementTree.Element:
    """The XML root of ``path`` (defused parser; errors name the file)."""
    try:
        root = safe_parse(path).getroot()
    except (ElementTree.ParseError, DefusedXmlException) as error:
        raise LogImportError(f"{path}: not a readable CommonRoad XML file ({type(error).__name__}: {error})") from error
    except OSError as error:
        raise LogImportError(f"{path}: {error}") from error
    if root.tag != "commonRoad":
        raise LogImportError(f"{path}: the root element is <{root.tag}>, not <commonRoad>")
    return root


def import_commonroad(path: str) -> RecordedLog:
    """One CommonRoad scenario as a :class:`RecordedLog` (``source`` ``ngsim`` for NGSIM-made scenarios, else
    ``commonroad``).

    :raises LogImportError: unreadable, of an unsupported version, without lanelets or without obstacles.
    """
    root = parse(path)
    version = root.get("commonRoadVersion", "")
    if version not in SUPPORTED_VERSIONS:
        raise LogImportError(
            f"{path}: CommonRoad version {version!r} is not supported ({', '.join(SUPPORTED_VERSIONS)})"
        )
    dt = float(root.get("timeStepSize", DT_S))
    if abs(dt - DT_S) > 1e-6:
        raise LogImportError(f"{path}: time step {dt} s; only {DT_S} s scenarios are supported")
    steps_in_seconds = version == "2018a"
    signs = _speed_signs(root, path)
    light_cycles = _light_cycles(root, path)
    records, extras, light_refs = _lanelets(root, path, signs)
    connectors = _intersection_connectors(root, records)
    if connectors:
        records = [
            LaneRecord(**{**r.__dict__, "is_connector": True}) if r.lane_id in connectors else r for r in records
        ]
    tokens, types, states, sizes = [], [], [], []
    for element in (
        list(root.findall("obstacle")) + list(root.findall("dynamicObstacle")) + list(root.findall("staticObstacle"))
    ):
        parsed = _obstacle(element, path, steps_in_seconds)
        if parsed is None:
            continue
        token, kind, rows, size = parsed
        tokens.append(token)
        types.append(kind)
        states.append(rows)
        sizes.append(size)
    if not tokens:
        raise LogImportError(f"{path}: the scenario has no obstacle with a trajectory")
    length = max(int(rows[:, 0].max()) for rows in states) + 1
    n = len(tokens)
    observed = np.zeros((length, n), dtype=bool)
    pose = np.zeros((length, n, 3))
    velocity = np.zeros((length, n, 2))
    size = np.zeros((length, n, 2))
    for k, rows in enumerate(states):
        step = rows[:, 0].astype(np.int64)
        observed[step, k] = True
        pose[step, k] = rows[:, 1:4]
        velocity[step, k] = rows[:, 4:5] * np.stack([np.cos(rows[:, 3]), np.sin(rows[:, 3])], 1)
        size[:, k] = sizes[k]
    static = np.array([t == int(AgentType.STATIC_OBJECT) for t in types])
    if static.any():  # static obstacles are there for the whole log
        first = np.argmax(observed[:, static], axis=0)
        pose[:, static] = pose[first, np.flatnonzero(static)][None]
        observed[:, static] = True
    tracks = tracks_history(tokens, np.array(types), observed, pose, velocity, size)
    try:
        scenario_map, notes = build_map(records, extras)
    except ValueError as error:
        raise LogImportError(f"{path}: {error}") from error
    lights = _lights(light_cycles, light_refs, scenario_map, length)
    source = "ngsim" if "NGSIM" in root.get("source", "") else "commonroad"
    return RecordedLog(
        source=source,
        path=os.path.abspath(path),
        log_id=root.get("benchmarkID", os.path.splitext(os.path.basename(path))[0]),
        time_s=np.arange(length) * DT_S,
        tracks=tracks,
        map=scenario_map,
        lights=lights,
        sdc_track=None,
        notes=tuple(notes),
    )


def _speed_signs(root: ElementTree.Element, path: str) -> Dict[str, float]:
    out = {}
    for sign in root.findall("trafficSign"):
        for element in sign.findall("trafficSignElement"):
            if (element.findtext("trafficSignID") or "").strip() in SPEED_LIMIT_SIGNS:
                value = element.find("additionalValue")
                if value is not None and value.text:
                    out[sign.get("id", "")] = _float(value, path, "speed sign value")
    return out


def _lanelets(root: ElementTree.Element, path: str, signs: Dict[str, float]):
    records: List[LaneRecord] = []
    extras = MapExtras()
    light_refs: Dict[str, List[str]] = {}
    for lanelet in root.findall("lanelet"):
        lane_id = lanelet.get("id", "")
        left = _points(lanelet.find("leftBound"), path, f"lanelet {lane_id} leftBound")
        right = _points(lanelet.find("rightBound"), path, f"lanelet {lane_id} rightBound")
        if len(left) < 2 or len(right) < 2:
            continue
        n = max(len(left), len(right), 2)
        left_r, right_r = _resample_count(left, n), _resample_count(right, n)
        center = 0.5 * (left_r + right_r)
        neighbors = tuple(
            element.get("ref", "")
            for tag in ("adjacentLeft", "adjacentRight")
            for element in lanelet.findall(tag)
            if element.get("drivingDir", "same") == "same"
        )
        speed = float("nan")
        if lanelet.find("speedLimit") is not None:
            speed = _float(lanelet.find("speedLimit"), path, f"lanelet {lane_id} speedLimit")
        for ref in lanelet.findall("trafficSignRef"):
            speed = signs.get(ref.get("ref", ""), speed)
        half = np.linalg.norm(left_r - right_r, axis=1) / 2.0
        records.append(
            LaneRecord(
                lane_id=lane_id,
                centerline=center,
                polygon=np.concatenate([left_r, right_r[::-1]]),
                half_widths_m=np.stack([half, half], 1),
                successors=tuple(e.get("ref", "") for e in lanelet.findall("successor")),
                predecessors=tuple(e.get("ref", "") for e in lanelet.findall("predecessor")),
                neighbors=neighbors,
                speed_limit_mps=speed,
            )
        )
        refs = [e.get("ref", "") for e in lanelet.findall("trafficLightRef")]
        stop = lanelet.find("stopLine")
        if stop is not None:
            refs += [e.get("ref", "") for e in stop.findall("trafficLightRef")]
            line = _points(stop, path, f"lanelet {lane_id} stopLine") if stop.find("point") is not None else None
            if line is None or len(line) < 2:
                line = np.stack([left_r[-1], right_r[-1]])
            direction = center[-1] - center[-2]
            direction = 0.5 * direction / max(np.linalg.norm(direction), 1e-9)
            ring = np.stack([line[0] - direction, line[0], line[-1], line[-1] - direction])
            extras.stop_lines.append(ring)
            extras.stop_line_lanes.append(lane_id)
        if refs:
            light_refs[lane_id] = list(dict.fromkeys(refs))
    return records, extras, light_refs


def _resample_count(line: np.ndarray, n: int) -> np.ndarray:
    line = clean_polyline(line)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])
    target = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(target, s, line[:, 0]), np.interp(target, s, line[:, 1])], 1)


def _intersection_connectors(root: ElementTree.Element, records: List[LaneRecord]) -> set:
    by_id = {r.lane_id: r for r in records}
    out = set()
    for intersection in root.findall("intersection"):
        for incoming in intersection.findall("incoming"):
            for lane in incoming.findall("incomingLanelet"):
                record = by_id.get(lane.get("ref", ""))
                if record is not None:
                    out.update(record.successors or ())
    return out


def _obstacle(element: ElementTree.Element, path: str, steps_in_seconds: bool):
    token = element.get("id", "")
    kind = (element.findtext("type") or "").strip()
    role = (element.findtext("role") or "").strip()
    agent_type = int(agent_type_of(kind))
    if role == "static" or element.tag == "staticObstacle":
        agent_type = int(AgentType.STATIC_OBJECT)
    rectangle = element.find("shape/rectangle")
    if rectangle is None:
        return None  # circles and polygons (rare in recorded scenarios) are left out
    size = (
        _float(rectangle.find("length"), path, f"obstacle {token} length"),
        _float(rectangle.find("width"), path, f"obstacle {token} width"),
    )
    states = []
    initial = element.find("initialState")
    for state in ([initial] if initial is not None else []) + list(element.findall("trajectory/state")):
        time = _exact(state.find("time"), path, f"obstacle {token} time")
        step = int(round(time / DT_S)) if steps_in_seconds else int(round(time))
        position = state.find("position/point")
        if position is None:
            continue
        x = _float(position.find("x"), path, f"obstacle {token} x")
        y = _float(position.find("y"), path, f"obstacle {token} y")
        heading = _exact(state.find("orientation"), path, f"obstacle {token} orientation")
        speed = (
            _exact(state.find("velocity"), path, f"obstacle {token} velocity")
            if state.find("velocity") is not None
            else 0.0
        )
        states.append((step, x, y, heading, speed))
    if not states:
        return None
    rows = np.array(sorted(dict((s[0], s) for s in states).values()), dtype=np.float64)
    rows = rows[rows[:, 0] >= 0]
    if not len(rows):
        return None
    return f"cr_{token}", agent_type, rows, size


def _light_cycles(root: ElementTree.Element, path: str) -> Dict[str, Tuple[np.ndarray, int, bool]]:
    """light id -> (per-step colour of one cycle, time offset [steps], active)."""
    out = {}
    for light in root.findall("trafficLight"):
        cycle = light.find("cycle")
        if cycle is None:
            continue
        colours: List[int] = []
        for element in cycle.findall("cycleElement"):
            duration = int(round(_float(element.find("duration"), path, "traffic light duration")))
            colour = COLORS.get((element.findtext("color") or "").strip(), TrafficLightStatus.UNKNOWN)
            colours += [int(colour)] * max(duration, 0)
        if not colours:
            continue
        offset = int(round(float(cycle.findtext("timeOffset") or 0)))
        active = (light.findtext("active") or "true").strip().lower() != "false"
        out[light.get("id", "")] = (np.array(colours, dtype=np.int64), offset, active)
    return out


def _lights(cycles, light_refs, scenario_map, length: int) -> Dict[str, np.ndarray]:
    """Light states per step on the connectors a light-controlled lanelet leads into (the lanelet itself when it is
    a connector or has no successor)."""
    out: Dict[str, np.ndarray] = {}
    lanes = scenario_map.lanes
    index = {lane_id: k for k, lane_id in enumerate(lanes.ids)}
    steps = np.arange(length)
    for lane_id, refs in light_refs.items():
        ref = next((r for r in refs if r in cycles), None)
        if ref is None or lane_id not in index:
            continue
        colours, offset, active = cycles[ref]
        if not active:
            continue
        states = colours[(steps - offset) % len(colours)]  # commonroad-io's rule: the cycle starts at the offset
        k = index[lane_id]
        targets = [lane_id] if lanes.is_connector[k] else list((lanes.successor_ids or ())[k]) or [lane_id]
        for target in targets:
            out[target] = states.copy()
    return out
