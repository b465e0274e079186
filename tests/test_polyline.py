"""The scorer's geometric queries: the nearest-point arc and the point-in-lane test are shapely's, and the cheap
filters before them drop nothing that could count."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from nuplan_te_planner.scoring.geometry import PolylineLocator
from nuplan_te_planner.scoring.scene_map import ReferencePath


def _lines():
    t = np.linspace(0.0, 1.0, 185)
    theta = np.linspace(0.0, np.pi, 120)
    return {
        "gentle curve, 1 m segments": np.stack([183.0 * t, 5.0 * np.sin(183.0 * t / 40.0)], -1),
        "hairpin": np.concatenate(
            [
                np.stack([np.linspace(-60.0, 0.0, 60), np.full(60, -6.0)], -1),
                np.stack([6.0 * np.sin(theta), -6.0 * np.cos(theta)], -1)[1:],
                np.stack([np.linspace(0.0, -60.0, 60), np.full(60, 6.0)], -1)[1:],
            ]
        ),
        "coarse, 50 m segments": np.array([[0.0, 0.0], [50.0, 0.0], [100.0, 10.0], [150.0, 40.0]]),
        "a loop": np.stack(
            [20.0 * np.cos(np.linspace(0, 2 * np.pi, 90)), 20.0 * np.sin(np.linspace(0, 2 * np.pi, 90))], -1
        ),
        "repeated vertex": np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 0.0], [20.0, 5.0]]),
    }


@pytest.mark.parametrize("name", sorted(_lines()))
def test_the_locator_gives_shapelys_arc_near_and_far_from_the_line(name):
    xy = _lines()[name]
    locator = PolylineLocator(xy)
    rng = np.random.default_rng(0)
    low, high = xy.min(axis=0) - 25.0, xy.max(axis=0) + 25.0
    near = locator.samples_xy[rng.integers(0, len(locator.samples_xy), 3000)] + rng.normal(0.0, 2.0, (3000, 2))
    points = np.concatenate([rng.uniform(low, high, (3000, 2)), near, xy])  # the vertices themselves too
    expected = shapely.line_locate_point(shapely.LineString(xy), shapely.points(points))
    for windowed in (True, None):
        np.testing.assert_allclose(locator.locate(points, windowed), expected, rtol=0, atol=1e-9)


def test_the_locator_of_a_line_of_no_length_and_of_points_that_are_not_finite():
    point = PolylineLocator(np.array([[3.0, 4.0], [3.0, 4.0]]))
    assert np.array_equal(point.locate(np.array([[0.0, 1.0]]), windowed=True), [0.0])
    for windowed in (True, False):
        located = PolylineLocator(np.array([[0.0, 0.0], [10.0, 0.0]])).locate(
            np.array([[np.nan, 0.0], [4.0, 2.0]]), windowed
        )
        assert np.isnan(located[0]) and located[1] == pytest.approx(4.0)
    with pytest.raises(ValueError, match="2 vertices"):
        PolylineLocator(np.zeros((1, 2)))


def _path(xy):
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    seg = np.diff(xy, axis=0)
    segment_heading = np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))
    heading = np.concatenate(
        [segment_heading[:1], 0.5 * (segment_heading[:-1] + segment_heading[1:]), segment_heading[-1:]]
    )
    n = len(xy)
    return ReferencePath(xy, arc, heading, np.zeros(n, int), np.full(n, np.nan), np.zeros(0))


@pytest.mark.parametrize("bend_rad", [0.0, 0.3, 1.2, 3.0])
def test_the_heading_filter_keeps_every_heading_that_is_off_the_paths_somewhere(bend_rad):
    t = np.linspace(0.0, 1.0, 60)
    path = _path(np.stack([100.0 * np.cos(bend_rad * t) * t, 100.0 * np.sin(bend_rad * t) * t], -1))
    headings = np.random.default_rng(1).uniform(-2 * np.pi, 2 * np.pi, 20000)
    limit = np.deg2rad(45.0)
    s = np.random.default_rng(2).uniform(0.0, path.length_m, 200)
    _, along = path.sample(s)  # the path's heading at 200 places along it
    off_somewhere = (np.abs(np.angle(np.exp(1j * (headings[:, None] - along[None, :])))) > limit).any(axis=1)
    kept = path.may_head_across(headings, limit)
    assert kept[off_somewhere].all()
    if bend_rad <= 0.3:  # a straight or gently bent path: traffic along it is filtered out
        assert not kept[np.abs(np.angle(np.exp(1j * (headings - along.mean())))) < 0.5 * limit - bend_rad].any()
    assert path.may_head_across(headings, np.deg2rad(95.0)).all()  # no filter past a right angle


def test_boxes_apart_along_the_first_ones_axes_never_overlap_and_the_filter_catches_most_that_do_not():
    from nuplan_te_planner.scoring.geometry import apart_along_first_axes, box_corners, polygons_overlap

    rng = np.random.default_rng(3)
    n = 20000
    heading_a, heading_b = rng.uniform(-np.pi, np.pi, n), rng.uniform(-np.pi, np.pi, n)
    length_a, width_a = rng.uniform(1.0, 6.0, n), rng.uniform(0.5, 2.5, n)
    length_b, width_b = rng.uniform(0.3, 12.0, n), rng.uniform(0.3, 2.6, n)
    offset = rng.uniform(-9.0, 9.0, (n, 2))
    centre_a = rng.uniform(-1e5, 1e5, (n, 2))  # at UTM-like coordinates, as recorded logs are
    overlap = polygons_overlap(
        box_corners(centre_a, heading_a, length_a, width_a),
        box_corners(centre_a + offset, heading_b, length_b, width_b),
    )
    apart = apart_along_first_axes(offset, heading_a, length_a, width_a, heading_b, length_b, width_b)
    assert not (apart & overlap).any()
    assert apart.sum() > 0.5 * (~overlap).sum()
    touching = apart_along_first_axes(np.array([[2.0, 0.0]]), np.zeros(1), 2.0, 1.0, np.zeros(1), 2.0, 1.0)
    assert not touching[0]  # boxes that touch are left to the full test, which counts them as overlapping


def test_the_point_in_lane_test_is_shapelys_intersects():
    from nuplan_te_planner.scenarios import traffic_scene
    from nuplan_te_planner.scoring.scene_map import ScoringMap

    scene = traffic_scene(20, seed=1)
    scoring_map = ScoringMap(scene)
    rng = np.random.default_rng(4)
    points = rng.uniform(scene.ego.current_pose[:2] - 80.0, scene.ego.current_pose[:2] + 80.0, (6000, 2))
    points[:2] = [np.nan, 0.0], [0.0, np.inf]
    expected = np.zeros((len(points), scoring_map.num_lanes), dtype=bool)
    finite = np.isfinite(points).all(axis=1)
    lane, point = shapely.STRtree(shapely.points(points[finite])).query(
        scoring_map.lane_polygons, predicate="intersects"
    )
    expected[np.flatnonzero(finite)[point], lane] = True
    inside = scoring_map.lanes_containing(points)
    assert inside.any() and np.array_equal(inside, expected)
    assert not scoring_map.lanes_containing(np.full((3, 2), np.nan)).any()
