"""The NMPC's climb preview (companion.climb_preview): stage heights raised for the orbit
heights past the horizon, as a climb-limited UAV needs them."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from companion.climb_preview import climb_preview, preview_stages, split_stages
from companion.datatypes import OrbitLookup
from companion.nmpc import Nmpc
from sim.kinematic import SyntheticOrbitSource, run_closed_loop, straight_route


def test_preview_stages_rounds_and_refuses_nonsense():
    assert preview_stages(0.5, 4.0) == 8
    assert preview_stages(0.5, 0.0) == 0
    assert preview_stages(0.5, 1.3) == 3
    for ts, s in ((0.5, -1.0), (0.5, float("nan")), (0.0, 4.0), (float("inf"), 4.0)):
        with pytest.raises(ValueError):
            preview_stages(ts, s)


def test_heights_rise_ahead_of_a_step_and_never_fall():
    h = np.full(7, 50.0)
    ahead = np.array([50.0, 50.0, 90.0, 90.0])  # stages 7..10: a 40 m step at stage 9
    out = climb_preview(h, ahead, np.ones(4, bool), 2.5)  # 5 m/s at 0.5 s
    # stage k sees M = 4 stages ahead; where the step (stage 9) is among them it needs
    # 90 - 2.5 (9 - k) to climb at 2.5 m per stage onto the step in time
    k = np.arange(7)
    want = np.where(9 - k <= 4, 90.0 - 2.5 * (9 - k), 50.0)
    np.testing.assert_allclose(out, want)
    assert out[4] == 50.0 and out[5] == pytest.approx(80.0) and out[6] == pytest.approx(82.5)
    down = climb_preview(np.full(7, 90.0), np.full(4, 40.0), np.ones(4, bool), 2.5)
    np.testing.assert_array_equal(down, 90.0)  # a step down is flown as before
    inside = np.array([50, 50, 50, 80, 50, 50, 50], float)  # a bump inside the horizon
    got = climb_preview(inside, np.full(4, 50.0), np.ones(4, bool), 10.0)
    np.testing.assert_allclose(got, [50, 60, 70, 80, 50, 50, 50])


def test_invalid_or_missing_ahead_stages_are_ignored():
    h = np.full(7, 50.0)
    ahead = np.array([np.nan, 200.0, -5.0, 300.0])
    valid = np.array([True, False, True, False])
    np.testing.assert_array_equal(climb_preview(h, ahead, valid, 2.5), h)
    np.testing.assert_array_equal(climb_preview(h, np.zeros(0), np.zeros(0, bool), 2.5), h)
    with pytest.raises(ValueError):
        climb_preview(h, np.zeros(3), np.zeros(4, bool), 2.5)
    with pytest.raises(ValueError):
        climb_preview(h, np.zeros(4), np.ones(4, bool), 0.0)


def test_split_stages():
    n = 11
    lk = OrbitLookup(np.arange(2 * n, dtype=float).reshape(n, 2), np.arange(n, dtype=float),
                     np.zeros(n), np.ones(n, bool))
    a, b = split_stages(lk, 7)
    assert a.height_m.tolist() == list(range(7)) and a.centre_xy_m.shape == (7, 2)
    assert b is not None and b.height_m.tolist() == [7, 8, 9, 10] and b.valid.shape == (4,)
    same, none = split_stages(a, 7)
    assert same is a and none is None


def _fly(params, preview_s):
    p = dataclasses.replace(params, nmpc=dataclasses.replace(params.nmpc,
                                                             climb_preview_s=preview_s))
    # the convoy drives east at 6 m/s; the orbit height steps 60 -> 110 m at x = 150 m
    src = SyntheticOrbitSource(height_m=60.0, offset_xy_m=(0.0, 20.0), height_step_m=50.0,
                               step_x_m=150.0)
    route = straight_route(6.0, 40.0)
    res = run_closed_loop([Nmpc(p) for _ in range(2)], route, src, p, duration_s=40.0)
    t_step = 150.0 / 6.0
    return res, t_step


def test_with_the_preview_the_pair_is_up_when_the_step_comes(params):
    """Without the preview the climb starts when the step enters the 3 s horizon and the UAVs
    are still far below the new orbit when the convoy reaches it; with the preview they have
    climbed most of the way; both fly the level orbit as before well ahead of the step."""
    off, t_step = _fly(params, 0.0)
    assert off.states.shape == (2, 81, 8)
    on, _ = _fly(params, params.nmpc.climb_preview_s)
    k = int(np.argmin(np.abs(on.t_s - t_step)))
    z_on, z_off = on.states[:, k, 2], off.states[:, k, 2]
    assert np.all(z_on > z_off + 10.0), (z_on, z_off)
    assert np.all(z_on > 60.0 + 25.0)  # more than half of the 50 m step climbed in time
    early = on.t_s < t_step - 10.0
    np.testing.assert_allclose(on.states[:, early, 2], off.states[:, early, 2], atol=0.5)
    # and the kinematic loop passed M = climb_preview_s / Ts stages past the horizon
    assert preview_stages(params.nmpc.ts_s, params.nmpc.climb_preview_s) > 0


def _one_step_input(params, ahead):
    from companion.datatypes import VehicleState
    from companion.guidance import GuidanceInput

    n1 = params.nmpc.horizon + 1
    c = np.tile([0.0, 0.0], (n1, 1))
    orbits = OrbitLookup(c, np.full(n1, 60.0), np.zeros(n1), np.ones(n1, bool))
    st = VehicleState(stamp_s=0.0, x_m=45.0, y_m=0.0, z_m=60.0, chi_rad=np.pi / 2,
                      gamma_rad=0.0, airspeed_m_s=20.0)
    return GuidanceInput(state=st, orbits=orbits, radius_m=params.orbit.r_d_m, ahead=ahead)


def test_the_nmpc_refuses_a_malformed_ahead_and_ignores_a_damaged_one(params):
    from companion.guidance import GuidanceError

    nmpc = Nmpc(params)
    bad = OrbitLookup(np.zeros((4, 2)), np.full(4, 90.0), np.zeros(4), np.ones(3, bool))
    with pytest.raises(GuidanceError, match="orbits ahead"):
        nmpc.step(_one_step_input(params, bad))
    # NaN or invalid stages ahead (a damaged table page) are ignored: the same plan as none
    m = 8
    damaged = OrbitLookup(np.full((m, 2), np.nan), np.full(m, np.nan), np.zeros(m),
                          np.zeros(m, bool))
    a = Nmpc(params).step(_one_step_input(params, damaged))
    b = Nmpc(params).step(_one_step_input(params, None))
    np.testing.assert_allclose(a.plan.states, b.plan.states, atol=1e-9)
    high = OrbitLookup(np.zeros((m, 2)), np.full(m, 120.0), np.zeros(m), np.ones(m, bool))
    c = Nmpc(params).step(_one_step_input(params, high))
    assert c.command.climb_rate_m_s > b.command.climb_rate_m_s + 0.5  # a real preview climbs now
