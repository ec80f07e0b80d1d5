"""Random street routes (sim.route_gen.random_routes): the held-out set the guidance
settings are judged on (sim.bench heldout), made as the shipped Cases 1-3 are."""

from __future__ import annotations

import numpy as np
import pytest

from gcs_bridge.urban import load_default_map
from sim.route_gen import random_routes


@pytest.fixture(scope="module")
def umap():
    return load_default_map()


def test_random_routes_are_deterministic_street_routes_at_the_speed(umap):
    a = random_routes(umap, 2, seed=5, speed=6.5, duration=30.0)
    b = random_routes(umap, 1, seed=5, speed=6.5, duration=30.0)  # the same first draw
    assert len(a) == 2 and len(b) == 1
    np.testing.assert_array_equal(a[0], b[0])
    assert not np.array_equal(a[0], a[1])
    for ra in a:
        assert ra.shape == (61, 3) and ra[-1, 0] == 30.0
        assert np.all(umap.building_at(ra[:, 1:]) < 0)  # every point in a street
        step = np.hypot(*np.diff(ra[:, 1:], axis=0).T)
        np.testing.assert_allclose(step, 6.5 * 0.5, rtol=0.05)  # played at the speed
    c = random_routes(umap, 1, seed=6, speed=6.5, duration=30.0)
    assert not np.array_equal(a[0], c[0])


def test_impossible_requests_say_so(umap):
    with pytest.raises(RuntimeError, match="only 0 of 2 random routes"):
        random_routes(umap, 2, seed=1, span_m=(5000.0, 6000.0), max_tries=50)


def test_the_no_fly_variant_puts_a_zone_on_the_orbit_away_from_the_start() -> None:
    from sim.bench.bench_heldout import NO_FLY_RADIUS_M, NO_FLY_START_CLEAR_M, no_fly_zone
    from sim.kinematic import SyntheticOrbitSource, straight_route

    route = straight_route(6.5, 45.0)
    src = SyntheticOrbitSource(60.0, offset_xy_m=(10.0, 0.0))
    zones = [no_fly_zone(route, src, i, 45.0) for i in range(12)]
    assert all(z is not None for z in zones)
    again = no_fly_zone(route, src, 3, 45.0)
    assert again == zones[3]  # deterministic in the route's index
    centre = route.at(np.array([0.4 * 45.0]))[0] + (10.0, 0.0)  # the orbit 40 % in (t = 18 s)
    starts = np.array([[55.0, 0.0], [-35.0, 0.0]])  # the start orbit at phases 0 and pi
    for z in zones:
        c = np.array([z.centre_x_m, z.centre_y_m])
        assert z.radius_m == NO_FLY_RADIUS_M
        assert np.hypot(*(c - centre)) == pytest.approx(45.0)  # on the orbit circle
        assert np.hypot(*(starts - c).T).min() >= NO_FLY_RADIUS_M + NO_FLY_START_CLEAR_M
    assert len({(z.centre_x_m, z.centre_y_m) for z in zones}) == 12  # bearings differ
    # no orbit at the zone's time (or at the start): no zone
    assert no_fly_zone(route, SyntheticOrbitSource(60.0, invalid_x_m=50.0), 0, 45.0) is None
