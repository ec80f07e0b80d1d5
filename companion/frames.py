"""Every frame and unit conversion of the project, in one place.

Local frame: ENU metres (x east, y north, z up) about a map origin given in WGS84.
The paper's course ``chi`` is measured from east, counter-clockwise. MAVLink uses lat/lon in
1e7 degrees, NED velocities in cm/s, heading from north clockwise in degrees (or centi-
degrees), altitude AMSL in mm. Nothing else in the project converts between these.

The geodetic <-> ENU conversion is the exact one through ECEF on the WGS84 ellipsoid, so
round trips are accurate to well below a millimetre anywhere a convoy mission is flown.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

_A = 6378137.0  # WGS84 semi-major axis (m)
_F = 1.0 / 298.257223563
_E2 = _F * (2.0 - _F)
G_M_S2 = 9.80665

FloatArray = NDArray[np.float64]


def wrap_pi(angle_rad: ArrayLike) -> FloatArray:
    """Wrap an angle (or array) to [-pi, pi)."""
    a = np.asarray(angle_rad, dtype=float)
    return np.asarray((a + math.pi) % (2.0 * math.pi) - math.pi)


def wrap_pi_scalar(angle_rad: float) -> float:
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


def course_to_heading_deg(chi_rad: float) -> float:
    """Paper course (from east, CCW, rad) -> compass heading (from north, CW, deg in [0, 360))."""
    return (90.0 - math.degrees(chi_rad)) % 360.0


def heading_deg_to_course(heading_deg: float) -> float:
    """Compass heading (from north, CW, deg) -> paper course (from east, CCW, rad in [-pi, pi))."""
    return wrap_pi_scalar(math.radians(90.0 - heading_deg))


def enu_to_ned(v: ArrayLike) -> FloatArray:
    """(e, n, u) -> (n, e, d); works on (..., 3) arrays."""
    a = np.asarray(v, dtype=float)
    return np.stack([a[..., 1], a[..., 0], -a[..., 2]], axis=-1)


def ned_to_enu(v: ArrayLike) -> FloatArray:
    """(n, e, d) -> (e, n, u); works on (..., 3) arrays."""
    a = np.asarray(v, dtype=float)
    return np.stack([a[..., 1], a[..., 0], -a[..., 2]], axis=-1)


def turn_rate_to_bank(turn_rate_rad_s: float, speed_m_s: float) -> float:
    """Coordinated turn: bank angle (rad) that gives turn rate w at speed v, atan(v w / g)."""
    return math.atan(speed_m_s * turn_rate_rad_s / G_M_S2)


def bank_to_turn_rate(bank_rad: float, speed_m_s: float) -> float:
    """Coordinated turn rate g tan(phi) / v (rad/s)."""
    return G_M_S2 * math.tan(bank_rad) / max(speed_m_s, 1e-3)


def lateral_accel_for_turn(turn_rate_rad_s: float, speed_m_s: float) -> float:
    """Lateral acceleration v w (m/s^2) of a turn at rate w and speed v."""
    return abs(speed_m_s * turn_rate_rad_s)


def _geodetic_to_ecef(lat_rad: FloatArray, lon_rad: FloatArray, h_m: FloatArray) -> FloatArray:
    sl, cl = np.sin(lat_rad), np.cos(lat_rad)
    n = _A / np.sqrt(1.0 - _E2 * sl * sl)
    return np.stack(
        [(n + h_m) * cl * np.cos(lon_rad), (n + h_m) * cl * np.sin(lon_rad), (n * (1 - _E2) + h_m) * sl],
        axis=-1,
    )


def _ecef_to_geodetic(xyz: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    x, y, z = xyz[..., 0], xyz[..., 1], xyz[..., 2]
    lon = np.arctan2(y, x)
    p = np.hypot(x, y)
    lat = np.arctan2(z, p * (1.0 - _E2))
    for _ in range(6):  # converges to < 1e-12 rad in 3-4 iterations near the surface
        sl = np.sin(lat)
        n = _A / np.sqrt(1.0 - _E2 * sl * sl)
        h = p / np.maximum(np.cos(lat), 1e-12) - n
        lat = np.arctan2(z, p * (1.0 - _E2 * n / (n + h)))
    sl = np.sin(lat)
    n = _A / np.sqrt(1.0 - _E2 * sl * sl)
    h = p / np.maximum(np.cos(lat), 1e-12) - n
    return lat, lon, h


@functools.lru_cache(maxsize=64)
def _frame_of(lat_deg: float, lon_deg: float, alt_m: float) -> tuple[FloatArray, FloatArray]:
    """(ENU rotation rows in ECEF, ECEF of the origin), computed once per origin."""
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    sl, cl, so, co = math.sin(lat), math.cos(lat), math.sin(lon), math.cos(lon)
    rot = np.array([[-so, co, 0.0], [-sl * co, -sl * so, cl], [cl * co, cl * so, sl]])
    ecef0 = _geodetic_to_ecef(np.radians(np.asarray(lat_deg)), np.radians(np.asarray(lon_deg)),
                              np.asarray(alt_m, dtype=float))
    rot.setflags(write=False)
    ecef0.setflags(write=False)
    return rot, ecef0


@dataclass(frozen=True, slots=True)
class GeoOrigin:
    """WGS84 origin of a local ENU frame. ``alt_m`` is the AMSL altitude of local z = 0."""

    lat_deg: float
    lon_deg: float
    alt_m: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.lat_deg) and -90.0 < self.lat_deg < 90.0):
            raise ValueError(f"origin latitude {self.lat_deg!r} is not in (-90, 90) degrees")
        if not (math.isfinite(self.lon_deg) and -180.0 <= self.lon_deg <= 180.0):
            raise ValueError(f"origin longitude {self.lon_deg!r} is not in [-180, 180] degrees")
        if not math.isfinite(self.alt_m):
            raise ValueError(f"origin altitude {self.alt_m!r} is not finite")

    def _rot(self) -> FloatArray:
        return _frame_of(self.lat_deg, self.lon_deg, self.alt_m)[0]

    def _ecef0(self) -> FloatArray:
        return _frame_of(self.lat_deg, self.lon_deg, self.alt_m)[1]

    def to_enu(self, lat_deg: ArrayLike, lon_deg: ArrayLike, alt_m: ArrayLike) -> FloatArray:
        """WGS84 (deg, deg, m AMSL) -> local ENU (..., 3) metres."""
        ecef = _geodetic_to_ecef(
            np.radians(np.asarray(lat_deg, dtype=float)),
            np.radians(np.asarray(lon_deg, dtype=float)),
            np.asarray(alt_m, dtype=float),
        )
        out: FloatArray = (ecef - self._ecef0()) @ self._rot().T
        return out

    def to_geodetic(self, enu: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Local ENU (..., 3) -> (lat_deg, lon_deg, alt_m AMSL)."""
        e = np.asarray(enu, dtype=float)
        ecef = e @ self._rot() + self._ecef0()
        lat, lon, h = _ecef_to_geodetic(ecef)
        return np.degrees(lat), np.degrees(lon), h

    # --- MAVLink integer encodings -------------------------------------------------------
    def mavlink_to_enu(self, lat_e7: int, lon_e7: int, alt_mm: int) -> FloatArray:
        """GLOBAL_POSITION_INT lat/lon (1e7 deg) and AMSL alt (mm) -> local ENU metres."""
        return self.to_enu(lat_e7 * 1e-7, lon_e7 * 1e-7, alt_mm * 1e-3)

    def enu_to_mavlink(self, enu: ArrayLike) -> tuple[int, int, int]:
        """Local ENU metres -> (lat 1e7 deg, lon 1e7 deg, AMSL alt mm) as ints."""
        lat, lon, alt = self.to_geodetic(np.asarray(enu, dtype=float).reshape(3))
        return int(round(float(lat) * 1e7)), int(round(float(lon) * 1e7)), int(round(float(alt) * 1e3))


def origin_of_table_meta(meta: object) -> GeoOrigin | None:
    """The map origin an orbit table's header carries (``meta.origin``), None when it has none;
    ValueError when it is malformed."""
    o = meta.get("origin") if isinstance(meta, dict) else None
    if not isinstance(o, dict):
        return None
    try:
        return GeoOrigin(float(o["lat_deg"]), float(o["lon_deg"]), float(o.get("alt_m", 0)))
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"bad origin in the table header ({exc})") from None


def ned_cm_s_to_enu_m_s(vx_cm_s: int, vy_cm_s: int, vz_cm_s: int) -> FloatArray:
    """GLOBAL_POSITION_INT velocity (NED, cm/s) -> ENU m/s."""
    return ned_to_enu(np.array([vx_cm_s, vy_cm_s, vz_cm_s], dtype=float) * 0.01)


def course_and_path_angle(v_enu_m_s: ArrayLike) -> tuple[float, float]:
    """Velocity (ENU) -> (course chi from east CCW, flight-path angle gamma), radians."""
    v = np.asarray(v_enu_m_s, dtype=float)
    horiz = math.hypot(float(v[0]), float(v[1]))
    return math.atan2(float(v[1]), float(v[0])), math.atan2(float(v[2]), max(horiz, 1e-9))


def course_rate_to_roll(turn_rate_rad_s: float, speed_m_s: float) -> float:
    """Paper course rate (CCW from above positive) -> aircraft roll angle (rad, right wing down
    positive, as MAVLink's ATTITUDE/SET_ATTITUDE_TARGET use it) of the coordinated turn.
    A left (CCW) turn needs a negative roll: roll = -atan(v w / g)."""
    return -math.atan(speed_m_s * turn_rate_rad_s / G_M_S2)


def roll_to_course_rate(roll_rad: float, speed_m_s: float) -> float:
    """Inverse of :func:`course_rate_to_roll`: -g tan(roll) / v."""
    return -G_M_S2 * math.tan(roll_rad) / max(speed_m_s, 1e-3)
