"""Small frozen value types shared by the companion's core and its edges.

All positions are in the local ENU frame (metres), angles in radians, the course ``chi``
from east counter-clockwise as in the paper.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class VehicleState:
    """One UAV's state as the paper's model sees it (Eq. 10), plus what telemetry adds."""

    stamp_s: float
    x_m: float
    y_m: float
    z_m: float
    chi_rad: float
    gamma_rad: float
    airspeed_m_s: float
    turn_rate_rad_s: float = 0.0
    path_angle_rate_rad_s: float = 0.0
    bank_rad: float = 0.0
    ground_speed_m_s: float = 0.0
    mode: str = ""
    armed: bool = False


@dataclass(frozen=True, slots=True)
class Orbit:
    """A desired loiter orbit: circle of ``radius_m`` about (centre) at ``height_m``."""

    centre_x_m: float
    centre_y_m: float
    height_m: float
    radius_m: float


@dataclass(frozen=True, slots=True)
class GuidanceCommand:
    """The NMPC's u = (u_v, u_wchi, u_wgamma): speed, turn rate, path-angle rate.

    ``climb_rate_m_s`` is the matching vertical speed (v sin gamma after one step), which
    is what autopilots accept.
    """

    airspeed_m_s: float
    turn_rate_rad_s: float
    path_angle_rate_rad_s: float
    climb_rate_m_s: float
