"""The one interface every guidance law (NMPC, LVFG) sits behind, and its value types.

A guidance law is stepped once per tick (2 Hz) with a :class:`GuidanceInput`: the UAV's
state, one desired orbit per horizon stage (``orbits`` from an ``OrbitSource`` lookup at
the predicted convoy positions for ``t = state.stamp_s + k * ts_s``, k = 0..N), the pair
UAV's last published plan (or None), and the circular no-fly zones. It returns a
:class:`GuidanceOutput`: the predicted plan over the horizon (publish it to the pair), the
first command to send, a status and the solve time.

Nothing here does I/O; solve times come from an injectable timer.
"""

from __future__ import annotations

import enum
import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from companion.datatypes import GuidanceCommand, OrbitLookup, VehicleState
from companion.model import IGAMMA, IV, IX, IZ, NU, NX

FloatArray = NDArray[np.float64]


class GuidanceError(ValueError):
    """A guidance input is malformed (wrong shapes, non-finite state). The message says what."""


class GuidanceStatus(enum.Enum):
    """What produced this tick's command."""

    OK = "ok"  # the law's own solution (NMPC converged / LVFG computed)
    SUBOPTIMAL = "suboptimal"  # NMPC stopped at max_iter with a usable, feasible-box iterate
    FALLBACK_SHIFT = "fallback_shift"  # solve failed or late: last plan shifted one step
    FALLBACK_LVFG = "fallback_lvfg"  # no usable last plan either: LVFG for this tick
    NO_ORBIT = "no_orbit"  # no valid orbit at any stage and none held: nominal loiter turn


@dataclass(frozen=True, slots=True)
class NoFlyZone:
    """A vertical cylinder the UAV must stay out of (horizontal distance only)."""

    centre_x_m: float
    centre_y_m: float
    radius_m: float

    def __post_init__(self) -> None:
        vals = (self.centre_x_m, self.centre_y_m, self.radius_m)
        if not all(math.isfinite(v) for v in vals) or self.radius_m <= 0:
            raise GuidanceError(f"no-fly zone needs a finite centre and radius > 0, got {vals}")


@dataclass(frozen=True, slots=True)
class PairPlan:
    """The pair UAV's predicted positions ``xyz_m`` (K, 3) at ``stamp_s + k * ts_s``."""

    stamp_s: float
    ts_s: float
    xyz_m: FloatArray

    def __post_init__(self) -> None:
        a = np.asarray(self.xyz_m, dtype=float)
        if a.ndim != 2 or a.shape[1] != 3 or a.shape[0] < 1:
            raise GuidanceError(f"pair plan xyz_m must be (K, 3) with K >= 1, got {a.shape}")
        if not np.all(np.isfinite(a)) or not math.isfinite(self.stamp_s) or not self.ts_s > 0:
            raise GuidanceError("pair plan must be finite with ts_s > 0")
        object.__setattr__(self, "xyz_m", a)

    def positions_at(self, times_s: NDArray[np.floating[Any]]) -> FloatArray:
        """Positions (len(times), 3) by linear interpolation, linear extrapolation past the end
        (from the last two points) and holding the first point before the start."""
        t = (np.asarray(times_s, dtype=float) - self.stamp_s) / self.ts_s
        a = self.xyz_m
        n = a.shape[0]
        if n == 1:
            return np.repeat(a, t.size, axis=0)
        i0 = np.clip(np.floor(t).astype(np.intp), 0, n - 2)
        f = np.maximum(t - i0, 0.0)  # > 1 past the end: the last segment extended
        out: FloatArray = a[i0] + f[:, None] * (a[i0 + 1] - a[i0])
        return out


@dataclass(frozen=True, slots=True)
class Plan:
    """Predicted states (N+1, 8) at ``stamp_s + k * ts_s`` and controls (N, 3)."""

    stamp_s: float
    ts_s: float
    states: FloatArray
    controls: FloatArray

    @property
    def horizon(self) -> int:
        return int(self.controls.shape[0])

    def positions(self) -> FloatArray:
        return np.asarray(self.states[:, IX : IZ + 1], dtype=float)

    def as_pair_plan(self) -> PairPlan:
        """What the pair UAV needs of this plan (its positions)."""
        return PairPlan(stamp_s=self.stamp_s, ts_s=self.ts_s, xyz_m=self.positions().copy())


@dataclass(frozen=True, slots=True)
class GuidanceInput:
    state: VehicleState
    orbits: OrbitLookup  # N+1 stages (k = 0..N); fewer/more is a GuidanceError
    radius_m: float  # desired orbit radius r_d (params.orbit.r_d_m)
    pair: PairPlan | None = None
    no_fly: tuple[NoFlyZone, ...] = ()
    # the orbits of the M stages past the horizon (k = N+1..N+M), for the NMPC's climb
    # preview (companion.climb_preview); None: no preview (LVFG ignores it)
    ahead: OrbitLookup | None = None


@dataclass(slots=True)
class GuidanceCounters:
    """Running counts since construction (or the last ``reset``)."""

    ticks: int = 0
    ok: int = 0
    suboptimal: int = 0
    failed: int = 0  # solver reported failure (or a non-finite result)
    late: int = 0  # solve took longer than the deadline
    fallback_shift: int = 0
    fallback_lvfg: int = 0
    no_orbit: int = 0
    orbit_filled: int = 0  # stages whose invalid orbit was filled from a neighbour
    circulation_recoveries: int = 0  # NMPC wrong-way recoveries started (companion.circulation)
    circulation_ticks: int = 0  # ticks flown with the recovery on
    zone_escape_tries: int = 0  # plans into a no-fly zone re-solved turning the other way
    zone_escapes: int = 0  # ... and the other way was the better plan
    # the most recent solve times only: a long flight must not grow memory without bound
    solve_time_s: deque[float] = field(default_factory=lambda: deque(maxlen=4096))


@dataclass(frozen=True, slots=True)
class GuidanceOutput:
    plan: Plan
    command: GuidanceCommand
    status: GuidanceStatus
    solve_time_s: float
    iterations: int = 0
    cost: float = math.nan
    detail: str = ""


class Guidance(Protocol):
    """NMPC or LVFG: stepped once per tick."""

    name: str

    @property
    def horizon(self) -> int: ...

    @property
    def ts_s(self) -> float: ...

    @property
    def counters(self) -> GuidanceCounters: ...

    def step(self, inp: GuidanceInput) -> GuidanceOutput: ...

    def not_flown(self) -> None:
        """The loop flew another law than the last step's output (its plan is not what the
        UAV follows)."""

    def reset(self) -> None: ...


def command_from_plan(states: FloatArray, controls: FloatArray) -> GuidanceCommand:
    """The first control of a plan as a command; the climb rate is v sin(gamma) one step on."""
    x1 = states[1]
    u0 = controls[0]
    return GuidanceCommand(
        airspeed_m_s=float(u0[0]),
        turn_rate_rad_s=float(u0[1]),
        path_angle_rate_rad_s=float(u0[2]),
        climb_rate_m_s=float(x1[IV] * math.sin(float(x1[IGAMMA]))),
    )


def check_input(inp: GuidanceInput, horizon: int) -> tuple[FloatArray, FloatArray, int]:
    """Validate an input; return (orbit centres (N+1, 2), heights (N+1,), filled count).

    Invalid stages are filled from the nearest valid stage (the orbit is held, never made
    up); with no valid stage at all the arrays are all NaN and the caller must not track.
    """
    s = inp.state
    vals = (s.x_m, s.y_m, s.z_m, s.chi_rad, s.gamma_rad, s.airspeed_m_s, s.stamp_s)
    if not all(math.isfinite(v) for v in vals):
        raise GuidanceError(f"vehicle state has a non-finite field: {s}")
    if not (math.isfinite(inp.radius_m) and inp.radius_m > 0):
        raise GuidanceError(f"orbit radius must be finite and > 0, got {inp.radius_m}")
    o = inp.orbits
    n1 = horizon + 1
    c = np.asarray(o.centre_xy_m, dtype=float)
    h = np.asarray(o.height_m, dtype=float)
    v = np.asarray(o.valid, dtype=bool)
    if c.shape != (n1, 2) or h.shape != (n1,) or v.shape != (n1,):
        raise GuidanceError(
            f"orbits must have N+1 = {n1} stages: centre_xy_m {c.shape}, height_m {h.shape}, "
            f"valid {v.shape}"
        )
    v = v & np.isfinite(c).all(axis=1) & np.isfinite(h) & (h > 0)
    if v.all():  # the usual case: nothing to fill
        return c, h, 0
    if not v.any():
        return np.full((n1, 2), np.nan), np.full(n1, np.nan), n1
    good = np.flatnonzero(v)
    near = good[np.abs(np.arange(n1)[:, None] - good[None, :]).argmin(axis=1)]
    return c[near].copy(), h[near].copy(), int(n1 - good.size)


def shifted(controls: FloatArray, steps: int) -> FloatArray | None:
    """Eq. (39): controls (N, 3) shifted by ``steps`` stages, the last control repeated at
    the end; None when ``steps`` uses the whole plan up (or is negative)."""
    n = int(controls.shape[0])
    if steps >= n or steps < 0:
        return None
    return np.concatenate([controls[steps:], np.repeat(controls[-1:], steps, axis=0)])


__all__ = [
    "NU",
    "NX",
    "FloatArray",
    "Guidance",
    "GuidanceCommand",
    "GuidanceCounters",
    "GuidanceError",
    "GuidanceInput",
    "GuidanceOutput",
    "GuidanceStatus",
    "NoFlyZone",
    "PairPlan",
    "Plan",
    "check_input",
    "command_from_plan",
    "shifted",
]
