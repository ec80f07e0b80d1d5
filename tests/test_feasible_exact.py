"""Exact LOS test and the paper-style area on small hand-made maps."""

from __future__ import annotations

import numpy as np
import pytest

from gcs_bridge.feasible import FeasibleArea, exact_visible
from gcs_bridge.urban.synthetic import box_map, empty_map


def test_wall_blocks_low_points_and_not_high_ones(params):
    # a 20 m tall wall 10..12 m east of the convoy
    m = box_map([(10.0, -50.0, 12.0, 50.0, 20.0)], bounds=(-400, -400, 400, 400))
    c = np.array([0.0, 0.0, 2.0])
    pts = np.array([
        [30.0, 0.0, 10.0],   # behind the wall, low: blocked
        [30.0, 0.0, 60.0],   # behind, above the shadow line (2 + 18 * 30 / 10 = 56): visible
        [30.0, 0.0, 55.0],   # just under the shadow line: blocked
        [-30.0, 0.0, 5.0],   # the other side: visible
        [11.0, 0.0, 10.0],   # inside the building: blocked
        [11.0, 0.0, 25.0],   # above its roof, line passes over the wall: visible
        [0.0, 0.0, 310.0],   # out of range
        [0.0, 0.0, -1.0],    # under ground
    ])
    got = exact_visible(m, c, pts, 300.0)
    assert got.tolist() == [False, True, False, True, False, True, False, False]
    for mode in ("sector", "ray"):
        fa = FeasibleArea.build(m, (0.0, 0.0), params, mode=mode)
        assert fa.contains(pts).tolist() == got.tolist()


def test_convoy_inside_building_sees_nothing(params):
    m = box_map([(-5.0, -5.0, 5.0, 5.0, 10.0)])
    pts = np.array([[0.0, 0.0, 50.0], [100.0, 0.0, 50.0]])
    assert not exact_visible(m, np.array([0.0, 0.0, 2.0]), pts, 300.0).any()
    fa = FeasibleArea.build(m, (0.0, 0.0), params)
    assert fa.inside_building >= 0
    assert not fa.contains(pts).any()
    assert fa.cross_section(50.0).is_empty or fa.cross_section(50.0).area == 0.0


def test_no_buildings_gives_the_range_ball(params):
    m = empty_map()
    rng = np.random.default_rng(3)
    pts = rng.uniform(-320, 320, size=(2000, 3))
    pts[:, 2] = np.abs(pts[:, 2])
    za = params.feasible.convoy_antenna_height_m
    inside = np.linalg.norm(pts - np.array([0, 0, za]), axis=1) <= params.feasible.r_com_max_m
    assert np.array_equal(exact_visible(m, np.array([0, 0, za]), pts, 300.0), inside)
    fa = FeasibleArea.build(m, (0.0, 0.0), params)
    assert np.array_equal(fa.contains(pts), inside)
    # the cross-section at 100 m is the (polygonised) range circle
    r = np.sqrt(300.0**2 - (100.0 - za) ** 2)
    assert fa.cross_section(100.0).area == pytest.approx(np.pi * r * r, rel=2e-3)
    assert np.allclose(np.hypot(*fa.boundary_points(100.0).T), r)


def test_non_finite_convoy_is_an_error(params):
    m = empty_map()
    with pytest.raises(ValueError, match="not finite"):
        exact_visible(m, np.array([np.nan, 0.0, 2.0]), np.zeros((1, 3)), 300.0)
    with pytest.raises(ValueError, match="not finite"):
        FeasibleArea.build(m, (np.inf, 0.0), params)
    with pytest.raises(ValueError, match="mode"):
        FeasibleArea.build(m, (0.0, 0.0), params, mode="bogus")


def test_non_finite_points_are_not_feasible(params):
    m = box_map([(10.0, -50.0, 12.0, 50.0, 20.0)], bounds=(-400, -400, 400, 400))
    pts = np.array([[np.nan, 0.0, 50.0], [0.0, np.inf, 50.0], [-30.0, 0.0, 50.0]])
    assert exact_visible(m, np.array([0.0, 0.0, 2.0]), pts, 300.0).tolist() == [False, False, True]
    fa = FeasibleArea.build(m, (0.0, 0.0), params)
    assert fa.contains(pts).tolist() == [False, False, True]


def test_courtyard_hole_walls_block_from_inside(params):
    """A convoy in the courtyard of a building with a hole: the hole's walls face it."""
    from shapely.geometry import Polygon

    from gcs_bridge.orbit import desired_orbit
    from gcs_bridge.urban.synthetic import polygon_map

    ring = [(-40, -40), (40, -40), (40, 40), (-40, 40)]
    hole = [(-10, -10), (-10, 10), (10, 10), (10, -10)]
    m = polygon_map([(Polygon(ring, [hole]), 20.0)], bounds=(-400, -400, 400, 400))
    c = np.array([0.0, 0.0, params.feasible.convoy_antenna_height_m])
    pts = np.array([
        [5.0, 0.0, 1.0],     # in the courtyard: visible
        [30.0, 0.0, 10.0],   # inside the building: blocked
        [60.0, 0.0, 30.0],   # behind the courtyard wall, under its shadow line: blocked
        [60.0, 0.0, 120.0],  # above the shadow line (2 + 18 * 60 / 10 = 110): visible
    ])
    want = [True, False, False, True]
    assert exact_visible(m, c, pts, 300.0).tolist() == want
    for mode in ("ray", "sector"):
        assert FeasibleArea.build(m, (0.0, 0.0), params, mode=mode).contains(pts).tolist() == want
    rng = np.random.default_rng(1)
    sample = rng.uniform([-80, -80, 0], [80, 80, 200], size=(3000, 3))
    ex = exact_visible(m, c, sample, 300.0)
    ap = FeasibleArea.build(m, (0.0, 0.0), params, mode="sector").contains(sample)
    assert not np.any(ap & ~ex) and np.mean(ap == ex) > 0.99
    o = desired_orbit(m, (0.0, 0.0), params)
    # a 45 m circle over a 20 m courtyard needs the 18 m walls' shadow cone to open to 45 m:
    # h >= 2 + 18 * (45 + |offset|) / 10
    assert o.ok and o.height_m >= 2 + 18 * 45 / 10


def test_vertical_section_matches_contains(params):
    m = box_map([(10.0, -50.0, 12.0, 50.0, 20.0)], bounds=(-400, -400, 400, 400))
    fa = FeasibleArea.build(m, (0.0, 0.0), params)
    s, floor, ceil = fa.vertical_section(0.0)
    i = np.searchsorted(s, 30.0)
    assert floor[i] == pytest.approx(2.0 + 18.0 * s[i] / 10.0)
    assert floor[np.searchsorted(s, 5.0)] == 0.0
    assert ceil[0] == pytest.approx(302.0)
    pts = np.column_stack([s[i] * np.ones(3), np.zeros(3), [floor[i] - 0.1, floor[i] + 0.1, ceil[i] + 0.1]])
    assert fa.contains(pts).tolist() == [False, True, False]


def test_exact_visible_threads_give_the_same_answer():
    from gcs_bridge.feasible_check import ball_points
    from gcs_bridge.urban import load_default_map

    m = load_default_map()
    c = np.array([530.0, 330.0, 2.0])
    pts = ball_points(c, 300.0, 5000, np.random.default_rng(2))
    one = exact_visible(m, c, pts, 300.0)
    assert 0.05 < one.mean() < 0.95
    assert np.array_equal(one, exact_visible(m, c, pts, 300.0, workers=2))
