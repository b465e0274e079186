"""Polyline primitives for building synthetic maps (global frame, metres, radians)."""

from __future__ import annotations

from typing import Sequence, Tuple

import numpy as np


def straight(start_xy: Sequence[float], heading_rad: float, length_m: float, spacing_m: float = 1.0) -> np.ndarray:
    """``(P, 2)`` points of a straight segment."""
    n = max(int(np.ceil(length_m / spacing_m)) + 1, 2)
    s = np.linspace(0.0, length_m, n)
    return np.asarray(start_xy, dtype=np.float64)[None] + s[:, None] * np.array(
        [np.cos(heading_rad), np.sin(heading_rad)]
    )


def arc(
    start_xy: Sequence[float], heading_rad: float, radius_m: float, angle_rad: float, spacing_m: float = 1.0
) -> np.ndarray:
    """``(P, 2)`` points of a circular arc starting at ``start_xy`` tangent to ``heading_rad``; ``angle_rad > 0``
    turns left (counter-clockwise), ``< 0`` right."""
    length = abs(angle_rad) * radius_m
    n = max(int(np.ceil(length / spacing_m)) + 1, 3)
    turn = np.sign(angle_rad)
    center = np.asarray(start_xy, dtype=np.float64) + radius_m * turn * np.array(
        [-np.sin(heading_rad), np.cos(heading_rad)]
    )
    phi0 = heading_rad - turn * np.pi / 2
    phi = phi0 + np.linspace(0.0, angle_rad, n)
    return center[None] + radius_m * np.stack([np.cos(phi), np.sin(phi)], axis=1)


def join(*pieces: np.ndarray) -> np.ndarray:
    """Concatenate polylines, dropping a repeated junction point."""
    out = [np.asarray(pieces[0], dtype=np.float64)]
    for piece in pieces[1:]:
        piece = np.asarray(piece, dtype=np.float64)
        if np.linalg.norm(piece[0] - out[-1][-1]) < 1e-6:
            piece = piece[1:]
        out.append(piece)
    return np.concatenate(out, axis=0)


def headings(line: np.ndarray) -> np.ndarray:
    """``(P,)`` heading of each point (segment direction; the last point repeats the previous one)."""
    seg = np.diff(line, axis=0)
    h = np.arctan2(seg[:, 1], seg[:, 0])
    return np.concatenate([h, h[-1:]])


def arc_length(line: np.ndarray) -> np.ndarray:
    """``(P,)`` cumulative arc length [m]."""
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])


def offset(line: np.ndarray, distance_m: float) -> np.ndarray:
    """The polyline shifted sideways by ``distance_m`` (left positive), point by point along the local normal."""
    h = headings(line)
    # average the headings of the two segments at interior points so that corners stay smooth
    seg = np.diff(line, axis=0)
    seg_h = np.arctan2(seg[:, 1], seg[:, 0])
    if len(seg_h) > 1:
        mid = np.arctan2(np.sin(seg_h[1:]) + np.sin(seg_h[:-1]), np.cos(seg_h[1:]) + np.cos(seg_h[:-1]))
        h = np.concatenate([seg_h[:1], mid, seg_h[-1:]])
    normal = np.stack([-np.sin(h), np.cos(h)], axis=1)
    return line + distance_m * normal


def lane_polygon(centerline: np.ndarray, width_m: float) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Left boundary, right boundary and the polygon ring (left forward, right backward) of a lane."""
    left = offset(centerline, width_m / 2.0)
    right = offset(centerline, -width_m / 2.0)
    return left, right, np.concatenate([left, right[::-1]], axis=0)


def resample(line: np.ndarray, spacing_m: float) -> np.ndarray:
    """The polyline resampled at a constant arc-length spacing (end points kept)."""
    s = arc_length(line)
    n = max(int(np.ceil(s[-1] / spacing_m - 1e-6)) + 1, 2)
    target = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(target, s, line[:, 0]), np.interp(target, s, line[:, 1])], axis=1)


def smooth(line: np.ndarray, window_m: float = 8.0, spacing_m: float = 1.0) -> np.ndarray:
    """A moving average over ``window_m`` of the polyline resampled at ``spacing_m``: curvature steps (an arc joined
    to a straight) become ramps, as drivers and clothoids make them; an arc of radius R moves inwards by about
    ``window^2 / (24 R)``. The ends are extended straight so that they stay in place."""
    points = resample(line, spacing_m)
    n = max(int(round(window_m / spacing_m)) | 1, 3)
    half = n // 2
    if len(points) < 3:
        return points
    head = points[0] + (points[0] - points[1])[None] * np.arange(half, 0, -1)[:, None]
    tail = points[-1] + (points[-1] - points[-2])[None] * np.arange(1, half + 1)[:, None]
    padded = np.concatenate([head, points, tail])
    kernel = np.ones(n) / n
    return np.stack([np.convolve(padded[:, k], kernel, mode="valid") for k in range(2)], axis=1)


def substring(line: np.ndarray, start_m: float, end_m: float) -> np.ndarray:
    """The part of a polyline between two arc lengths, with interpolated end points."""
    s = arc_length(line)
    inside = (s > start_m + 1e-9) & (s < end_m - 1e-9)
    ends = [np.array([np.interp(v, s, line[:, 0]), np.interp(v, s, line[:, 1])]) for v in (start_m, end_m)]
    return np.concatenate([ends[0][None], line[inside], ends[1][None]], axis=0)


def blend(
    line_a: np.ndarray, line_b: np.ndarray, start_m: float, length_m: float, spacing_m: float = 1.0
) -> np.ndarray:
    """A path that follows ``line_a`` and moves onto ``line_b`` (parallel, same direction) over ``length_m`` from arc
    length ``start_m`` with a smooth (smoothstep) lateral transition: a lane change."""
    a = resample(line_a, spacing_m)
    s = arc_length(a)
    # the point of b closest to each point of a, by arc length along b (parallel lines)
    b = resample(line_b, spacing_m)
    sb = arc_length(b)
    bx = np.interp(s, sb, b[:, 0])
    by = np.interp(s, sb, b[:, 1])
    x = np.clip((s - start_m) / max(length_m, 1e-6), 0.0, 1.0)
    w = 3 * x**2 - 2 * x**3
    return np.stack([(1 - w) * a[:, 0] + w * bx, (1 - w) * a[:, 1] + w * by], axis=1)
