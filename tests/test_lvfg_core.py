"""The LVFG baseline: the vector field, convergence onto the orbit, phase keeping."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.datatypes import OrbitLookup
from companion.guidance import GuidanceError, GuidanceInput, GuidanceStatus, PairPlan
from companion.lvfg import Lvfg, LvfgGains, field_velocity
from companion.model import vehicle_state
from sim.kinematic import SyntheticOrbitSource, initial_states, run_closed_loop, straight_route


def test_field_is_tangent_on_the_circle_and_points_inwards_outside() -> None:
    v = field_velocity(np.array([45.0, 0.0]), 45.0, 20.0)
    np.testing.assert_allclose(v, [0.0, 20.0], atol=1e-9)  # counter-clockwise on the orbit
    far = field_velocity(np.array([400.0, 0.0]), 45.0, 20.0)
    assert far[0] < -19.0  # heads (almost) straight at the centre from far away
    inside = field_velocity(np.array([10.0, 0.0]), 45.0, 20.0)
    assert inside[0] > 0  # pushed outwards from inside
    assert np.linalg.norm(field_velocity(np.array([60.0, -30.0]), 45.0, 20.0)) == pytest.approx(20.0)


def test_two_uavs_converge_onto_a_moving_orbit_with_phase_180(params) -> None:
    route = straight_route(5.0, 30.0)
    src = SyntheticOrbitSource(70.0, offset_xy_m=(10.0, -5.0))
    x0 = initial_states(np.array([-60.0, 40.0]), 50.0, 30.0, 20.0, (0.3, 1.0))
    res = run_closed_loop([Lvfg(params), Lvfg(params)], route, src, params, x0=x0)
    rel = res.states[:, :, :2] - res.orbit_centre_xy_m[None]
    err = np.abs(np.hypot(rel[..., 0], rel[..., 1]) - params.orbit.r_d_m)
    assert err[:, 0].max() > 20.0
    assert err[:, -10:].mean() < 3.0
    assert np.abs(res.states[:, -10:, 2] - 70.0).mean() < 1.0
    ph = np.arctan2(rel[..., 1], rel[..., 0])
    sep = np.degrees(np.abs(((ph[0] - ph[1]) % (2 * math.pi)) - math.pi))
    assert sep[0] > 100 and sep[-10:].mean() < 25.0


def test_commands_stay_within_table_i(params) -> None:
    g = Lvfg(params)
    n = params.nmpc.horizon
    far = OrbitLookup(np.tile([900.0, -700.0], (n + 1, 1)), np.full(n + 1, 200.0), np.zeros(n + 1), np.ones(n + 1, bool))
    out = g.step(GuidanceInput(vehicle_state(np.array([0, 0, 30, 0, 0, 20, 0, 0.0]), 0.0), far, 45.0,
                               PairPlan(0.0, 0.5, np.array([[0.0, 1.0, 30.0]]))))
    u = out.plan.controls
    assert out.status is GuidanceStatus.OK
    assert np.all(np.abs(u[:, 0] - params.uav.v0_m_s) <= params.uav.v_max_m_s + 1e-9)
    assert np.all(np.abs(u[:, 1]) <= params.uav.w_chi_max_rad_s + 1e-9)
    assert np.all(np.abs(u[:, 2]) <= params.uav.w_gamma_max_rad_s + 1e-9)
    assert out.command.climb_rate_m_s > 0  # climbs towards 200 m


def test_no_orbit_flies_the_nominal_loiter_turn(params) -> None:
    g = Lvfg(params)
    n = params.nmpc.horizon
    none = OrbitLookup(np.full((n + 1, 2), np.nan), np.full(n + 1, np.nan), np.zeros(n + 1), np.zeros(n + 1, bool))
    out = g.step(GuidanceInput(vehicle_state(np.array([0, 0, 30, 0, 0.1, 20, 0, 0.0]), 0.0), none, 45.0))
    assert out.status is GuidanceStatus.NO_ORBIT and g.counters.no_orbit == 1
    assert out.command.turn_rate_rad_s == pytest.approx(params.uav.v0_m_s / 45.0)
    assert out.command.path_angle_rate_rad_s < 0  # levels out


def test_bad_input_and_gains_are_rejected(params) -> None:
    g = Lvfg(params)
    n = params.nmpc.horizon
    o = OrbitLookup(np.zeros((n, 2)), np.full(n, 50.0), np.zeros(n), np.ones(n, bool))
    with pytest.raises(GuidanceError, match="N\\+1"):
        g.step(GuidanceInput(vehicle_state(np.array([0, 0, 30, 0, 0, 20, 0, 0.0]), 0.0), o, 45.0))
    with pytest.raises(ValueError, match="gain"):
        LvfgGains(k_chi_1_s=-1.0)
    with pytest.raises(ValueError, match="horizon"):
        Lvfg(params, horizon=0)
