"""Small frozen value types shared by the companion's core and its edges.

All positions are in the local ENU frame (metres), angles in radians, the course ``chi``
from east counter-clockwise as in the paper.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray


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


@dataclass(frozen=True, slots=True)
class OrbitLookup:
    """Desired orbits for N convoy positions (one per horizon stage, say).

    ``centre_xy_m`` (N, 2) is the absolute orbit centre in the local frame, ``height_m`` (N,)
    the orbit height, ``std_m`` (N,) the GP predictive std of the height (0 for exact orbits),
    ``valid`` (N,) False where the position is outside the table, masked, or has no orbit:
    never a made-up value (the other fields are NaN there).
    """

    centre_xy_m: NDArray[np.float64]
    height_m: NDArray[np.float64]
    std_m: NDArray[np.float64]
    valid: NDArray[np.bool_]


class OrbitSource(Protocol):
    """Anything that gives desired orbits for convoy positions: an orbit table on the board,
    the exact geometry on the ground."""

    def lookup(self, xy_m: NDArray[np.float64]) -> OrbitLookup: ...
