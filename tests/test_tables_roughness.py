"""The orbit-roughness benchmark's own tools agree with the exact orbit they probe."""

from __future__ import annotations

import numpy as np

from companion.params import load_default_params
from gcs_bridge.orbit import desired_orbits
from gcs_bridge.tables_check import held_out_positions
from gcs_bridge.urban import load_default_map
from sim.bench.bench_orbit_roughness import _mean_centre, _rms, _with_steps


def test_mean_centre_reproduces_the_exact_orbits_centre() -> None:
    umap, params = load_default_map(), load_default_params()
    q = held_out_positions(umap, (250.0, 150.0, 650.0, 450.0), 40, 3)
    res = desired_orbits(umap, q, params)
    ok = np.flatnonzero(res.ok)
    assert len(ok) > 20
    lifted = 0
    for i in ok:
        c = _mean_centre(umap, params, q[i], float(res.height_m[i]))
        np.testing.assert_allclose(c, res.centre_xy_m[i], atol=1e-6)
        lifted += res.height_m[i] > params.orbit.h_min_m + 1.0
    assert lifted  # not only orbits on the floor


def test_rms_change_and_finer_steps() -> None:
    from types import SimpleNamespace

    params = load_default_params()
    fine = _with_steps(params, 0.25, 0.5)
    assert (fine.feasible.azimuth_step_deg, fine.feasible.height_step_m) == (0.25, 0.5)
    assert fine.orbit == params.orbit
    q = np.array([[10.0, 20.0], [30.0, 40.0], [50.0, 60.0]])
    a = SimpleNamespace(height_m=np.array([40.0, 50.0, np.nan]), centre_xy_m=q + 5.0)
    # the convoy moves 1 m east, the orbit with it (offset unchanged), 2 m higher
    q2 = q + np.array([1.0, 0.0])
    b = SimpleNamespace(height_m=a.height_m + 2.0, centre_xy_m=a.centre_xy_m + np.array([1.0, 0.0]))
    ok = np.array([True, True, False])  # the third pair has no orbit: left out
    assert _rms(a, b, q, q2, ok) == (2.0, 0.0)
    # the centre staying put while the convoy moves is a 1 m offset change
    c = SimpleNamespace(height_m=a.height_m, centre_xy_m=a.centre_xy_m)
    assert _rms(a, c, q, q2, ok) == (0.0, 1.0)
