from __future__ import annotations

import math

import numpy as np
import pytest

from companion import frames
from companion.frames import GeoOrigin

ORIGIN = GeoOrigin(51.9037117, 4.4484964, 0.0)


def test_geodetic_round_trip_sub_millimetre():
    rng = np.random.default_rng(1)
    enu = rng.uniform([-3000, -3000, -50], [3000, 3000, 500], size=(200, 3))
    lat, lon, alt = ORIGIN.to_geodetic(enu)
    back = ORIGIN.to_enu(lat, lon, alt)
    assert np.max(np.abs(back - enu)) < 1e-6


def test_east_north_up_directions():
    e = ORIGIN.to_enu(ORIGIN.lat_deg, ORIGIN.lon_deg + 0.001, 0.0)
    n = ORIGIN.to_enu(ORIGIN.lat_deg + 0.001, ORIGIN.lon_deg, 0.0)
    u = ORIGIN.to_enu(ORIGIN.lat_deg, ORIGIN.lon_deg, 10.0)
    assert e[0] > 60 and abs(e[1]) < 0.1
    assert n[1] > 110 and abs(n[0]) < 1e-6
    assert u[2] == pytest.approx(10.0, abs=1e-6)


def test_mavlink_integer_round_trip():
    enu = np.array([123.4, -56.7, 80.25])
    lat, lon, alt = ORIGIN.enu_to_mavlink(enu)
    back = ORIGIN.mavlink_to_enu(lat, lon, alt)
    assert np.max(np.abs(back - enu)) < 0.02  # 1e-7 deg is about 1.1 cm


@pytest.mark.parametrize(("chi_deg", "hdg"), [(0, 90), (90, 0), (180, 270), (-90, 180), (45, 45)])
def test_course_heading(chi_deg, hdg):
    assert frames.course_to_heading_deg(math.radians(chi_deg)) == pytest.approx(hdg)
    assert frames.wrap_pi_scalar(frames.heading_deg_to_course(hdg) - math.radians(chi_deg)) == pytest.approx(0, abs=1e-12)


def test_ned_enu_and_velocity():
    v = frames.ned_cm_s_to_enu_m_s(100, 200, -50)  # north 1, east 2, down -0.5
    assert v.tolist() == [2.0, 1.0, 0.5]
    assert frames.enu_to_ned(frames.ned_to_enu([1, 2, 3])).tolist() == [1, 2, 3]
    chi, gamma = frames.course_and_path_angle([0.0, 10.0, 0.0])
    assert chi == pytest.approx(math.pi / 2) and gamma == 0.0


def test_bank_turn_rate_inverse():
    phi = frames.turn_rate_to_bank(0.3, 20.0)
    assert frames.bank_to_turn_rate(phi, 20.0) == pytest.approx(0.3)
    assert math.degrees(math.atan(5.66 / frames.G_M_S2)) == pytest.approx(30.0, abs=0.05)


@pytest.mark.parametrize("lat", [float("nan"), 91.0, -90.0])
def test_bad_origin(lat):
    with pytest.raises(ValueError, match="latitude"):
        GeoOrigin(lat, 4.0)
