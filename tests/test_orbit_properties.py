"""Orbit properties on the real map and generated districts: the circle lies in the true
feasible area, h_d is the lowest height that works (checked independently with shapely),
the inscribed centre is never higher, batched == single, threads change nothing."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely.geometry import Point

from gcs_bridge.feasible import FeasibleArea, exact_visible
from gcs_bridge.feasible_check import street_positions
from gcs_bridge.orbit import desired_orbit, desired_orbits
from gcs_bridge.urban import load_default_map
from gcs_bridge.urban.synthetic import generated_district


@pytest.fixture(scope="module")
def umap():
    return load_default_map()


def _inscribed(params):
    return dataclasses.replace(params, orbit=dataclasses.replace(params.orbit, centre="inscribed"))


def _circle_in_true_area(m, params, xy, o, n=720):
    za = params.feasible.convoy_antenna_height_m
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ring = np.column_stack([o.centre_x_m + o.radius_m * np.cos(t), o.centre_y_m + o.radius_m * np.sin(t),
                            np.full(n, o.height_m)])
    return exact_visible(m, np.array([xy[0], xy[1], za]), ring, params.feasible.r_com_max_m)


def test_orbit_circle_inside_true_area_real_map(umap, params):
    rng = np.random.default_rng(21)
    xy = street_positions(umap, 40, rng)
    for p in (params, _inscribed(params)):
        res = desired_orbits(umap, xy, p)
        assert res.ok.mean() > 0.9
        for i in np.flatnonzero(res.ok):
            vis = _circle_in_true_area(umap, p, xy[i], res[i])
            assert vis.all(), (xy[i], res[i], np.flatnonzero(~vis)[:5])


def test_h_d_is_the_lowest_height_that_fits(umap, params):
    rng = np.random.default_rng(4)
    xy = street_positions(umap, 25, rng)
    dh = params.feasible.height_step_m
    checked = 0
    for c in xy:
        o = desired_orbit(umap, c, params)
        assert o.ok, o.reason
        area = FeasibleArea.build(umap, c, params, mode="sector")
        h0 = max(params.orbit.h_min_m, o.tallest_building_m + params.orbit.eps2_m)
        assert o.height_m >= h0 - 1e-9
        sec = area.cross_section(o.height_m)
        centre = Point(o.centre_x_m, o.centre_y_m)
        assert sec.contains(centre)
        assert sec.exterior.distance(centre) >= o.radius_m - 1e-6
        # the paper's centre: the mean of the boundary points
        assert np.allclose(area.boundary_points(o.height_m).mean(axis=0), [o.centre_x_m, o.centre_y_m])
        for h in np.arange(h0, o.height_m - 1e-9, dh):  # every lower height fails
            below = area.cross_section(h)
            cb = Point(*area.boundary_points(h).mean(axis=0))
            assert not (below.contains(cb) and below.exterior.distance(cb) >= o.radius_m - 1e-6), h
            checked += 1
    assert checked > 0  # some positions needed more than the floor height


def test_inscribed_centre_is_never_higher(umap, params):
    rng = np.random.default_rng(8)
    xy = street_positions(umap, 80, rng)
    mean = desired_orbits(umap, xy, params)
    ins = desired_orbits(umap, xy, _inscribed(params))
    assert np.all(ins.ok >= mean.ok)
    both = mean.ok & ins.ok
    assert np.all(ins.height_m[both] <= mean.height_m[both])
    assert np.any(ins.height_m[both] < mean.height_m[both])


def test_batched_equals_single_and_threads(umap, params):
    rng = np.random.default_rng(2)
    xy = np.vstack([street_positions(umap, 80, rng), [[500.0, 300.0], [-50.0, 10.0]]])
    one = desired_orbits(umap, xy, params, workers=1)
    two = desired_orbits(umap, xy, params, workers=2)
    seen = []
    chunked = desired_orbits(umap, xy, params, workers=2, chunk=25, progress=lambda d, t: seen.append((d, t)))
    assert seen == [(25, 82), (50, 82), (75, 82), (82, 82)]
    for f in ("centre_xy_m", "height_m", "ok", "reason_code"):
        np.testing.assert_array_equal(getattr(one, f), getattr(two, f))
        np.testing.assert_array_equal(getattr(one, f), getattr(chunked, f))
    for i in (0, 7, 80, 81):
        s = desired_orbit(umap, xy[i], params)
        assert s.ok == one[i].ok and s.reason == one[i].reason
        if s.ok:
            assert (s.centre_x_m, s.centre_y_m, s.height_m) == (one[i].centre_x_m, one[i].centre_y_m, one[i].height_m)


@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 10_000), pos=st.tuples(st.floats(0, 1), st.floats(0, 1)),
       inscribed=st.booleans())
def test_orbit_circle_inside_true_area_generated(params, seed, pos, inscribed):
    m = generated_district(seed, size_m=400.0)
    p = _inscribed(params) if inscribed else params
    # a street point: on the grid lines between blocks
    x = 7.0 + 74.0 * int(pos[0] * 5)
    y = 400.0 * pos[1]
    o = desired_orbit(m, (x, y), p)
    if not o.ok:
        assert o.reason
        return
    assert _circle_in_true_area(m, p, (x, y), o).all()
