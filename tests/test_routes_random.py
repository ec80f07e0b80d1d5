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
