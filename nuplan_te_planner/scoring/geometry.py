"""Vectorised oriented-box geometry for the scorer (numpy; any leading batch shape).

Corners are ordered as nuPlan's ``OrientedBox``: front-left, rear-left, rear-right, front-right, so the front bumper
is the segment from corner 0 to corner 3 (what nuPlan's collision classification tests against).
"""

from __future__ import annotations

from functools import cached_property
from typing import Optional

import numpy as np
import shapely
from scipy.spatial import cKDTree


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


def apart_along_first_axes(
    offset_xy: np.ndarray,
    heading_a: np.ndarray,
    length_a: np.ndarray,
    width_a: np.ndarray,
    heading_b: np.ndarray,
    length_b: np.ndarray,
    width_b: np.ndarray,
) -> np.ndarray:
    """``(...)`` bool: boxes ``a`` and ``b`` (centre of ``b`` at ``offset_xy (..., 2)`` [m] from ``a``'s) are apart
    along one of ``a``'s own two axes: two of :func:`polygons_overlap`'s four separating-axis tests, from the centres
    and headings alone (a cheap filter before it: True only where it finds no overlap; a margin of 1 um keeps
    touching boxes, which overlap, on the full test)."""
    turned = np.asarray(heading_b) - np.asarray(heading_a)
    turned_cos, turned_sin = np.abs(np.cos(turned)), np.abs(np.sin(turned))
    half_lb, half_wb = 0.5 * np.asarray(length_b), 0.5 * np.asarray(width_b)
    reach_along = 0.5 * np.asarray(length_a) + half_lb * turned_cos + half_wb * turned_sin
    reach_across = 0.5 * np.asarray(width_a) + half_lb * turned_sin + half_wb * turned_cos
    cos_a, sin_a = np.cos(heading_a), np.sin(heading_a)
    dx, dy = offset_xy[..., 0], offset_xy[..., 1]
    along = np.abs(dx * cos_a + dy * sin_a)
    across = np.abs(dy * cos_a - dx * sin_a)
    return (along > reach_along + 1e-6) | (across > reach_across + 1e-6)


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


class PolylineLocator:
    """Arc length [m] along a polyline of the point nearest to each query point: what shapely's
    ``line_locate_point`` gives (GEOS: the first segment of least distance, its projection clamped to it), computed
    from the segments near each point instead of all of them.

    A KD-tree of points ``spacing_m`` apart along the line (:attr:`samples_xy`) finds the nearest one; the segments
    within an arc window around it, wide enough for a straight line at that distance, give the candidate. It is the
    nearest unless the line passes near the point again outside the window (a hairpin, the inside of a curve):
    then a sample outside the window lies within the candidate's distance plus half a spacing, which a ball query
    counts, and those points go to shapely. So the result is always shapely's (to rounding).

    Few points or few segments go to shapely directly (:attr:`WINDOWED_MIN_SEGMENTS`, :attr:`WINDOWED_MIN_TESTS`):
    GEOS tests every segment at ~20 ns each, the window costs ~50 us a call and ~1-2 us a point.

    :param xy: ``(P, 2)`` vertices [m], ``P >= 2`` (a line of length 0 locates every point at 0).
    """

    #: The window is used for lines of at least this many segments ...
    WINDOWED_MIN_SEGMENTS = 64
    #: ... and calls that would cost GEOS at least this many point-segment tests.
    WINDOWED_MIN_TESTS = 8192

    def __init__(self, xy: np.ndarray, spacing_m: float = 1.0) -> None:
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        if len(xy) < 2:
            raise ValueError(f"a polyline needs at least 2 vertices, got {len(xy)}")
        self.xy = xy
        self._start = xy[:-1]
        self._delta = np.diff(xy, axis=0)
        self._length2 = (self._delta**2).sum(-1)
        self._length = np.sqrt(self._length2)
        self.arc_m = np.concatenate([[0.0], np.cumsum(self._length)])
        count = max(2, int(np.ceil(self.arc_m[-1] / spacing_m)) + 1)
        #: ``(S,)`` arc lengths [m] of the samples, evenly spaced from 0 to the line's length.
        self.sample_arc_m = np.linspace(0.0, self.arc_m[-1], count)
        #: spacing [m] of the samples (at most ``spacing_m``)
        self.spacing_m = float(self.sample_arc_m[1] - self.sample_arc_m[0])

    @cached_property
    def samples_xy(self) -> np.ndarray:
        """``(S, 2)`` the samples [m] at :attr:`sample_arc_m`."""
        arc, xy = self.arc_m, self.xy
        return np.stack([np.interp(self.sample_arc_m, arc, xy[:, 0]), np.interp(self.sample_arc_m, arc, xy[:, 1])], -1)

    @cached_property
    def tree(self) -> cKDTree:
        """A KD-tree of :attr:`samples_xy` (built on first use)."""
        return cKDTree(self.samples_xy)

    @cached_property
    def line(self) -> shapely.LineString:
        return shapely.LineString(self.xy)

    def locate(self, points_xy: np.ndarray, windowed: Optional[bool] = None) -> np.ndarray:
        """``(N,)`` arc lengths [m] of the points ``(N, 2)`` nearest the line (NaN for non-finite points).

        :param windowed: True: from the segments near each point; False: shapely's; None: the window for many
            points on a line of many segments, else shapely's (the same result)."""
        points = np.asarray(points_xy, dtype=np.float64).reshape(-1, 2)
        s = np.full(len(points), np.nan)
        finite = np.isfinite(points).all(axis=1)
        if not finite.any():
            return s
        if self.spacing_m == 0.0:  # a line of length 0
            s[finite] = 0.0
            return s
        q = points[finite]
        segments = len(self._start)
        if windowed is None:
            windowed = segments >= self.WINDOWED_MIN_SEGMENTS and len(q) * segments >= self.WINDOWED_MIN_TESTS
        if not windowed:
            s[finite] = shapely.line_locate_point(self.line, shapely.points(q))
            return s
        spacing = self.spacing_m
        distance, nearest = self.tree.query(q)
        s_near = self.sample_arc_m[nearest]
        # arc half-width of the window: on a straight line the samples within (distance + half a spacing) of a
        # point lie within sqrt(distance * spacing + spacing^2 / 4) of its foot, the foot within half a spacing of
        # the nearest sample; the window holds them with a margin
        reach = np.sqrt(2.0 * distance * spacing + 2.0 * spacing * spacing) + spacing
        last = len(self._start) - 1
        lo = np.clip(np.searchsorted(self.arc_m, s_near - reach, side="right") - 1, 0, last)
        hi = np.maximum(np.clip(np.searchsorted(self.arc_m, s_near + reach, side="left") - 1, 0, last), lo)
        segment = np.minimum(lo[:, None] + np.arange(int((hi - lo).max()) + 1), hi[:, None])  # (N, K)
        relative = q[:, None, :] - self._start[segment]
        delta = self._delta[segment]
        length2 = self._length2[segment]
        along = relative[..., 0] * delta[..., 0] + relative[..., 1] * delta[..., 1]
        fraction = np.clip(along / np.where(length2 > 0, length2, 1.0), 0.0, 1.0)
        off_x = relative[..., 0] - fraction * delta[..., 0]
        off_y = relative[..., 1] - fraction * delta[..., 1]
        distance2 = off_x * off_x + off_y * off_y
        best = np.argmin(distance2, axis=1)  # the first of least distance, as GEOS
        rows = np.arange(len(q))
        chosen = segment[rows, best]
        located = self.arc_m[chosen] + fraction[rows, best] * self._length[chosen]
        # the check: every sample within the candidate's distance + half a spacing lies in the window's samples
        radius = np.sqrt(distance2[rows, best]) + 0.5 * spacing + 1e-9
        in_ball = self.tree.query_ball_point(q, radius, return_length=True)
        first = np.searchsorted(self.sample_arc_m, s_near - reach + 0.5 * spacing, side="left")
        stop = np.searchsorted(self.sample_arc_m, s_near + reach - 0.5 * spacing, side="right")
        window = first[:, None] + np.arange(max(int((stop - first).max()), 1))
        gap = q[:, None, :] - self.samples_xy[np.minimum(window, len(self.sample_arc_m) - 1)]
        in_window = ((window < stop[:, None]) & ((gap**2).sum(-1) <= radius[:, None] ** 2)).sum(axis=1)
        elsewhere = in_ball > in_window
        if elsewhere.any():
            located[elsewhere] = shapely.line_locate_point(self.line, shapely.points(q[elsewhere]))
        s[finite] = located
        return s
