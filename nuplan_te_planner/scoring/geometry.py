"""Vectorised oriented-box geometry for the scorer (numpy; any leading batch shape).

Corners are ordered as nuPlan's ``OrientedBox``: front-left, rear-left, rear-right, front-right, so the front bumper
is the segment from corner 0 to corner 3 (what nuPlan's collision classification tests against).
"""

from __future__ import annotations

import numpy as np


def box_corners(center_xy: np.ndarray, heading: np.ndarray, length: np.ndarray, width: np.ndarray) -> np.ndarray:
    """``(..., 4, 2)`` corners [m] of boxes with centre ``(..., 2)``, heading ``(...)``, length and width ``(...)``."""
    c, s = np.cos(heading), np.sin(heading)
    half_l, half_w = np.asarray(length) / 2.0, np.asarray(width) / 2.0
    forward = np.stack([c, s], axis=-1) * np.asarray(half_l)[..., None]
    left = np.stack([-s, c], axis=-1) * np.asarray(half_w)[..., None]
    center = np.asarray(center_xy)
    return np.stack(
        [center + forward + left, center - forward + left, center - forward - left, center + forward - left], -2
    )


def polygons_overlap(corners_a: np.ndarray, corners_b: np.ndarray) -> np.ndarray:
    """Separating-axis test of convex quadrilaterals ``(..., 4, 2)`` pairwise over the leading axes -> ``(...)`` bool.

    Touching counts as overlap (as shapely's ``intersects``). A segment may be passed as a degenerate quadrilateral
    ``(p, q, q, p)``: its zero-length edges give zero axes, which never separate.
    """
    a, b = np.broadcast_arrays(np.asarray(corners_a, dtype=np.float64), np.asarray(corners_b, dtype=np.float64))
    edges = np.concatenate([a[..., [1, 2], :] - a[..., [0, 1], :], b[..., [1, 2], :] - b[..., [0, 1], :]], axis=-2)
    ax, ay = -edges[..., 1], edges[..., 0]  # (..., 4) edge normals, unnormalised
    low_a, high_a = _projected_span(ax, ay, a)
    low_b, high_b = _projected_span(ax, ay, b)
    separated = (high_a < low_b) | (high_b < low_a)  # (..., 4 axes)
    return ~(separated[..., 0] | separated[..., 1] | separated[..., 2] | separated[..., 3])


def _projected_span(ax: np.ndarray, ay: np.ndarray, corners: np.ndarray):
    """The smallest and largest projection ``(..., 4 axes)`` of the four ``corners (..., 4, 2)`` on each axis.

    Element-wise minima and maxima of the four corners' projections: a reduction over an axis of four is several
    times slower in numpy (the scorer's TTC and collision checks test thousands of box pairs a step)."""
    p0, p1, p2, p3 = (ax * corners[..., k, None, 0] + ay * corners[..., k, None, 1] for k in range(4))
    low = np.minimum(np.minimum(p0, p1), np.minimum(p2, p3))
    high = np.maximum(np.maximum(p0, p1), np.maximum(p2, p3))
    return low, high


def segment_as_polygon(start_xy: np.ndarray, end_xy: np.ndarray) -> np.ndarray:
    """A segment as the degenerate quadrilateral ``(..., 4, 2)`` that :func:`polygons_overlap` accepts."""
    return np.stack([start_xy, end_xy, end_xy, start_xy], axis=-2)


def relative_angle(pose: np.ndarray, point_xy: np.ndarray) -> np.ndarray:
    """Angle [rad, 0..pi] between a pose's heading and the direction to a point (nuPlan's relative angle)."""
    dx = point_xy[..., 0] - pose[..., 0]
    dy = point_xy[..., 1] - pose[..., 1]
    norm = np.hypot(dx, dy)
    cos = (np.cos(pose[..., 2]) * dx + np.sin(pose[..., 2]) * dy) / np.where(norm > 0, norm, 1.0)
    return np.arccos(np.clip(np.where(norm > 0, cos, 1.0), -1.0, 1.0))
