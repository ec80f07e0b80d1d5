"""Desired orbit (Eq. 4): simple maps, reasons, the OrbitSource contract."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from companion.datatypes import OrbitLookup, OrbitSource
from gcs_bridge.orbit import ExactOrbitSource, desired_orbit, desired_orbits
from gcs_bridge.urban.synthetic import box_map, empty_map


def test_no_buildings_orbit_at_h_min_above_convoy(params):
    m = empty_map()
    for xy in [(0.0, 0.0), (123.4, -56.7)]:
        o = desired_orbit(m, xy, params)
        assert o.ok, o.reason
        assert o.height_m == pytest.approx(params.orbit.h_min_m)
        assert o.radius_m == params.orbit.r_d_m
        assert np.hypot(o.centre_x_m - xy[0], o.centre_y_m - xy[1]) < 1e-6


def test_reasons(params):
    m = box_map(
        [(-5, -5, 5, 5, 10.0), (100, -1, 400, 0, 400.0), (-300, 900, 300, 901, 220.0),
         (-300, 903, 300, 904, 220.0)],
        bounds=(-400, -400, 400, 1200),
    )
    inside = desired_orbit(m, (0.0, 0.0), params)
    assert not inside.ok and "inside a building" in inside.reason
    assert np.isnan(inside.height_m)
    out = desired_orbit(m, (1000.0, 0.0), params)
    assert not out.ok and "outside the map" in out.reason
    tall = desired_orbit(m, (150.0, -20.0), params)
    assert not tall.ok and "h_max" in tall.reason
    canyon = desired_orbit(m, (0.0, 902.0), params)  # 2 m slot between two 220 m walls
    assert not canyon.ok and "no height" in canyon.reason, canyon.reason
    nan = desired_orbits(m, np.array([[np.nan, 0.0]]), params)
    assert not nan.ok[0] and "not finite" in nan.reason(0)
    with pytest.raises(ValueError, match="no orbit"):
        inside.to_orbit()


def test_eps2_floor_over_the_tallest_building_in_range(params):
    m = box_map([(50, 50, 60, 60, 33.0), (-1000, -1000, -990, -990, 80.0)],
                bounds=(-1000, -1000, 400, 400))
    o = desired_orbit(m, (0.0, 0.0), params)
    assert o.ok
    assert o.tallest_building_m == 33.0  # the 80 m tower is out of range
    assert o.height_m >= 33.0 + params.orbit.eps2_m
    p2 = dataclasses.replace(params, orbit=dataclasses.replace(params.orbit, eps2_m=20.0))
    assert desired_orbit(m, (0.0, 0.0), p2).height_m >= 53.0


def test_exact_orbit_source_is_an_orbit_source(params):
    m = box_map([(20, -50, 30, 50, 15.0)], bounds=(-400, -400, 400, 400))
    src: OrbitSource = ExactOrbitSource(m, params)
    xy = np.array([[0.0, 0.0], [25.0, 0.0], [-100.0, 40.0]])
    lk = src.lookup(xy)
    assert isinstance(lk, OrbitLookup)
    assert lk.centre_xy_m.shape == (3, 2) and lk.height_m.shape == (3,)
    assert lk.valid.tolist() == [True, False, True]
    assert np.isnan(lk.height_m[1]) and np.isnan(lk.centre_xy_m[1]).all()
    assert lk.std_m[0] == 0.0
    one = desired_orbit(m, xy[0], params)
    assert lk.height_m[0] == one.height_m and lk.centre_xy_m[0, 0] == one.centre_x_m


def test_empty_batches(params):
    m = empty_map()
    r = desired_orbits(m, np.zeros((0, 2)), params)
    assert len(r) == 0 and r.centre_xy_m.shape == (0, 2)
    assert ExactOrbitSource(m, params).lookup(np.zeros((0, 2))).valid.shape == (0,)
