"""Open-loop flight of our JSBSim aircraft (sim/aircraft/relay_uav): trim, a 45 deg turn and
the climb performance, in the real JSBSim from PyPI."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.fdm import Fdm, FdmError, G, Wind


@pytest.fixture(scope="module")
def fdm() -> Fdm:
    return Fdm()


def _fly(f: Fdm, seconds: float) -> list:
    out = []
    for _ in range(int(seconds * 10)):
        f.step(12)
        out.append(f.state())
    return out


def test_trims_at_20_m_s_level_and_holds_open_loop(fdm: Fdm) -> None:
    tr = fdm.trim(20.0)
    assert 0.3 < tr.throttle < 0.8
    assert abs(math.degrees(tr.alpha_rad)) < 5.0
    s0 = fdm.state()
    track = _fly(fdm, 10.0)  # controls frozen: open loop
    s1 = track[-1]
    assert abs(s1.airspeed_m_s - 20.0) < 0.5
    assert abs(s1.alt_amsl_m - s0.alt_amsl_m) < 4.0  # a trace of phugoid, no divergence
    assert max(abs(s.roll_rad) for s in track) < math.radians(3.0)
    assert max(abs(s.climb_m_s) for s in track) < 0.5


def test_holds_45_deg_coordinated_turn_radius_near_theory(fdm: Fdm) -> None:
    bank = math.radians(45.0)
    fdm.trim(20.0, bank_rad=bank)
    track = _fly(fdm, 8.0)
    rolls = np.array([s.roll_rad for s in track])
    alphas = np.array([s.alpha_rad for s in track])
    assert np.all(np.abs(rolls - bank) < math.radians(4.0))
    assert np.all(alphas < math.radians(10.0))  # stall (CL max) is at 14 deg
    assert max(abs(s.beta_rad) for s in track) < math.radians(2.0)  # coordinated
    # radius from the course rate and the ground speed (no wind)
    crs = np.unwrap([s.course_rad for s in track])
    rate = (crs[-1] - crs[0]) / (len(track) - 1) * 10.0
    v = np.mean([s.groundspeed_m_s for s in track])
    r = v / rate
    r_theory = v * v / (G * math.tan(float(np.mean(rolls))))
    assert abs(r - r_theory) / r_theory < 0.12, (r, r_theory)
    # and from the positions: fit a circle to the ground track
    lat0 = track[0].lat_deg
    xy = np.array([[(s.lon_deg - track[0].lon_deg) * 111320.0 * math.cos(math.radians(lat0)),
                    (s.lat_deg - lat0) * 110540.0] for s in track])
    a = np.c_[2 * xy, np.ones(len(xy))]
    sol, *_ = np.linalg.lstsq(a, (xy ** 2).sum(1), rcond=None)
    r_fit = math.sqrt(sol[2] + sol[0] ** 2 + sol[1] ** 2)
    assert abs(r_fit - r) / r < 0.05


def test_sustains_a_50_deg_bank_at_20_m_s(fdm: Fdm) -> None:
    fdm.trim(20.0, bank_rad=math.radians(50.0))
    track = _fly(fdm, 5.0)
    assert all(abs(math.degrees(s.roll_rad) - 50.0) < 4.0 for s in track)
    assert all(s.alpha_rad < math.radians(10.0) for s in track)
    assert abs(track[-1].alt_amsl_m - track[0].alt_amsl_m) < 4.0


def test_climbs_at_least_2_m_s(fdm: Fdm) -> None:
    fdm.trim(20.0, throttle=1.0)
    track = _fly(fdm, 5.0)
    climb = (track[-1].alt_amsl_m - track[0].alt_amsl_m) / 4.9
    assert climb >= 2.0
    assert abs(track[-1].airspeed_m_s - 20.0) < 1.5


def test_top_speed_at_least_30_m_s_and_stall_well_below_cruise(fdm: Fdm) -> None:
    tr = fdm.trim(30.0)
    assert tr.throttle < 0.98
    # slow flight: 15 m/s level needs far less than the 14 deg stall alpha
    tr = fdm.trim(15.0)
    assert math.degrees(tr.alpha_rad) < 8.0


def test_steady_wind_drifts_the_ground_track() -> None:
    with Fdm() as f:
        f.set_wind(Wind(8.0, 270.0))  # from the west: blows east
        f.trim(20.0, heading_deg=0.0)
        _fly(f, 5.0)
        s = f.state()
        assert 6.0 < s.v_east_m_s < 10.0
        assert abs(s.airspeed_m_s - 20.0) < 1.0
        assert f.prop("atmosphere/total-wind-east-fps") * 0.3048 == pytest.approx(8.0, abs=0.1)


def test_turbulence_and_gust_move_the_aircraft_but_not_crash() -> None:
    with Fdm() as f:
        f.trim(20.0)
        f.set_wind(Wind(6.0, 200.0, "moderate"))
        f.cosine_gust(5.0, (0.0, 0.0, -1.0))
        track = _fly(f, 4.0)
        assert max(abs(s.roll_rad) for s in track) > math.radians(0.5)
        assert all(math.isfinite(s.alt_amsl_m) for s in track)


def test_bad_inputs_are_refused() -> None:
    with pytest.raises(FdmError, match="no aircraft"):
        Fdm("no_such_plane")
    with pytest.raises(ValueError, match="turbulence"):
        Wind(3.0, 0.0, "hurricane")
    with pytest.raises(ValueError, match="must be numbers"):
        Wind.parse("fast,north")
    with Fdm() as f:
        with pytest.raises(FdmError, match="trim airspeed"):
            f.trim(80.0)
        with pytest.raises(FdmError, match="not finite"):
            f.reset(float("nan"), 4.0, 100.0, 0.0, 20.0)
