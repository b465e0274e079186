"""Reusable road layouts for the scenario families: straight and curved multi-lane roads, a four-way junction.

Right-hand traffic, metres, global frame. Every layout adds its elements to a :class:`MapBuilder` and returns the ids a
family needs to place actors and a route.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from nuplan_te_planner.scenarios import geometry
from nuplan_te_planner.scenarios.map import MapBuilder

ARMS = ("E", "N", "W", "S")
_UNIT = {"E": np.array([1.0, 0.0]), "N": np.array([0.0, 1.0]), "W": np.array([-1.0, 0.0]), "S": np.array([0.0, -1.0])}


def _right(v: np.ndarray) -> np.ndarray:
    return np.array([v[1], -v[0]])


@dataclass(frozen=True)
class Road:
    """A road of consecutive roadblocks: ``lanes[b][i]`` is lane ``i`` (0 = rightmost) of block ``b``."""

    roadblocks: Tuple[str, ...]
    lanes: Tuple[Tuple[str, ...], ...]

    def lane_path(self, lane: int, blocks: Optional[Sequence[int]] = None) -> List[str]:
        blocks = range(len(self.roadblocks)) if blocks is None else blocks
        return [self.lanes[b][lane] for b in blocks]


def road(
    builder: MapBuilder,
    prefix: str,
    centerline: np.ndarray,
    lanes: int,
    block_length_m: float = 50.0,
    speed_limit_mps: Optional[float] = None,
    shoulder_m: float = 0.5,
) -> Road:
    """Lanes parallel to ``centerline`` (the rightmost lane's centre), cut into roadblocks, connected block to block.
    Lane ``i`` lies ``i`` lane widths to the left. Each roadblock also gets a road segment from kerb to kerb: the lanes
    plus ``shoulder_m`` on both sides (nuPlan's road segments reach the kerb, beyond the lane boundaries)."""
    line = geometry.resample(np.asarray(centerline, dtype=np.float64), builder.spacing_m)
    s = geometry.arc_length(line)
    cuts = np.unique(np.concatenate([np.arange(0.0, s[-1], block_length_m), [s[-1]]]))
    if len(cuts) > 2 and cuts[-1] - cuts[-2] < block_length_m / 3:
        cuts = np.delete(cuts, -2)
    width = builder.lane_width_m
    blocks, lane_ids = [], []
    for b in range(len(cuts) - 1):
        piece = geometry.substring(line, cuts[b], cuts[b + 1])
        block = f"{prefix}{b}"
        ids = []
        for i in range(lanes):
            ids.append(
                builder.lane(f"{block}_l{i}", geometry.offset(piece, i * width), block, speed_limit_mps=speed_limit_mps)
            )
        right_kerb = geometry.offset(piece, -width / 2 - shoulder_m)
        left_kerb = geometry.offset(piece, (lanes - 0.5) * width + shoulder_m)
        builder.road_segment(np.concatenate([left_kerb, right_kerb[::-1]]))
        blocks.append(block)
        lane_ids.append(tuple(ids))
    for b in range(len(blocks) - 1):
        for i in range(lanes):
            builder.connect(lane_ids[b][i], lane_ids[b + 1][i])
    return Road(tuple(blocks), tuple(lane_ids))


def _bezier(p0: np.ndarray, control: np.ndarray, p1: np.ndarray, spacing_m: float) -> np.ndarray:
    approx = np.linalg.norm(control - p0) + np.linalg.norm(p1 - control)
    t = np.linspace(0.0, 1.0, max(int(np.ceil(approx / spacing_m)) * 2, 4))[:, None]
    curve = (1 - t) ** 2 * p0 + 2 * (1 - t) * t * control + t**2 * p1
    return geometry.resample(curve, spacing_m)


@dataclass(frozen=True)
class Junction:
    """A four-way junction centred on ``center``: per arm an incoming road (towards the centre) and an outgoing road,
    and the connectors ``connectors[(from_arm, to_arm)]`` with their roadblock connectors."""

    center: np.ndarray
    half_size_m: float
    incoming: Dict[str, Road]
    outgoing: Dict[str, Road]
    connectors: Dict[Tuple[str, str], str]
    connector_blocks: Dict[Tuple[str, str], str]
    crosswalks: Dict[str, np.ndarray]

    @staticmethod
    def turn(arm: str, movement: str) -> str:
        """The exit arm of a movement ("straight", "left", "right") entering from ``arm``."""
        travel = -_UNIT[arm]
        target = {"straight": travel, "left": np.array([-travel[1], travel[0]]), "right": _right(travel)}[movement]
        return next(a for a in ARMS if np.allclose(_UNIT[a], target))

    def route(self, arm: str, movement: str) -> Tuple[str, ...]:
        exit_arm = self.turn(arm, movement)
        return (
            self.incoming[arm].roadblocks
            + (self.connector_blocks[(arm, exit_arm)],)
            + self.outgoing[exit_arm].roadblocks
        )

    def lane_path(self, arm: str, movement: str) -> List[str]:
        exit_arm = self.turn(arm, movement)
        return (
            self.incoming[arm].lane_path(0) + [self.connectors[(arm, exit_arm)]] + self.outgoing[exit_arm].lane_path(0)
        )


def junction(
    builder: MapBuilder,
    arm_length_m: float = 100.0,
    center: Sequence[float] = (0.0, 0.0),
    lights: bool = False,
    crosswalks: bool = True,
    speed_limit_mps: Optional[float] = None,
    prefix: str = "",
) -> Junction:
    """One lane each way on four arms; straight, left and right connectors from every arm. ``prefix`` starts every
    id of the junction's elements (several junctions on one map need different prefixes)."""
    c = np.asarray(center, dtype=np.float64)
    w = builder.lane_width_m
    h = w + 8.0  # junction half size: road half width plus a corner margin (turn radii of about 10 and 13 m)
    incoming, outgoing = {}, {}
    for arm in ARMS:
        u = _UNIT[arm]
        n_in = _right(-u) * (w / 2)
        n_out = _right(u) * (w / 2)
        line_in = c + n_in + np.outer(np.linspace(h + arm_length_m, h, 10), u)
        line_out = c + n_out + np.outer(np.linspace(h, h + arm_length_m, 10), u)
        incoming[arm] = road(builder, f"{prefix}in{arm}", line_in, 1, speed_limit_mps=speed_limit_mps)
        outgoing[arm] = road(builder, f"{prefix}out{arm}", line_out, 1, speed_limit_mps=speed_limit_mps)
    connectors, blocks = {}, {}
    for arm in ARMS:
        start = builder.centerline(incoming[arm].lanes[-1][0])[-1]
        for movement in ("straight", "left", "right"):
            exit_arm = Junction.turn(arm, movement)
            end = builder.centerline(outgoing[exit_arm].lanes[0][0])[0]
            if movement == "straight":
                control = (start + end) / 2
            else:
                d0, d1 = -_UNIT[arm], _UNIT[exit_arm]
                # intersection of start + a d0 and end - b d1
                matrix = np.stack([d0, d1], axis=1)
                a, _ = np.linalg.solve(matrix, end - start)
                control = start + a * d0
            block = f"{prefix}x{arm}{exit_arm}"
            lane_id = builder.lane(
                f"{block}_l0",
                _bezier(start, control, end, builder.spacing_m),
                block,
                connector=True,
                speed_limit_mps=speed_limit_mps,
            )
            builder.connect(incoming[arm].lanes[-1][0], lane_id)
            builder.connect(lane_id, outgoing[exit_arm].lanes[0][0])
            if lights:
                builder.traffic_light(lane_id)
                builder.stop_line(lane_id)
            connectors[(arm, exit_arm)] = lane_id
            blocks[(arm, exit_arm)] = block
    g = h + 2.5  # the junction's paved area includes the kerb returns at its corners
    builder.intersection(c + np.array([[g, g], [-g, g], [-g, -g], [g, -g]]))
    walks = {}
    if crosswalks:
        for arm in ARMS:
            u = _UNIT[arm]
            side = _right(u) * (w + 0.5)
            near, far = c + u * (h + 0.5), c + u * (h + 3.5)
            ring = np.array([near + side, far + side, far - side, near - side])
            builder.crosswalk(ring)
            walks[arm] = ring
    return Junction(c, h, incoming, outgoing, connectors, blocks, walks)
