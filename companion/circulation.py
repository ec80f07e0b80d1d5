"""Which way round a UAV circles its orbit, and the NMPC's wrong-way recovery rule.

The paper's cost (Eqs. 12-17) fixes the orbit direction only through the turn-rate term
``r_wchi (u_wchi - w0)^2``. A UAV that is circling clockwise (handed over that way, pushed
across the centre by an orbit jump, a large climb) is then in a local minimum the 3 s
horizon cannot see out of: turning round takes 5 s and costs radius. Two UAVs circling
opposite ways cannot keep 180 degrees apart, which defeats the relay.

- :func:`circulation_ratio` says which way the UAV's course takes it round the orbit
  centre, relative to the centre's own motion (:func:`centre_velocity`, which follows the
  convoy): ``a = sqrt(2) (r x (v0 e_chi - v_c))_z / (v0 sqrt(|r|^2 + r_d^2))`` with
  ``e_chi`` the unit course vector: +1 along the orbit counter-clockwise (the NMPC's and
  LVFG's direction) with a still centre, -1 clockwise, fading to 0 at the centre (where
  the direction means nothing) and bounded far away. The course flown at the nominal
  speed v0, not the velocity: with the true speed the optimiser can dodge the term by
  slowing down (seen in SITL, PX4 Case 1: 10 m/s and 128 m from the centre while the orbit
  drove away); without the centre's motion a UAV that follows the convoy past the centre
  looks wrong-way. Written once for floats and CasADi symbols.
- :func:`circulation_shortfall` is the smooth hinge ``(sqrt(a^2 + eps^2) - a) / 2``
  (about max(0, -a)): ~0 the right way round, ~1 circling the wrong way, a gradient
  everywhere for the SQP. The NMPC adds ``q_circ * shortfall^2 / 2`` per stage, but only
  while recovering: always on, it also fights the radius term whenever the desired orbit
  jumps past the UAV (measured in docs/results.md).
- The recovery is off by default (``params.nmpc.q_circ = 0``): measured, it brings
  wrong-way UAVs round but does not make Table II better (docs/results.md).
- :class:`CirculationMonitor` decides when: ``a < -wrong_way_ratio`` for ``wrong_way_s``
  seconds of state stamps starts a recovery; ``a > +wrong_way_ratio`` for ``wrong_way_s``
  ends it. A gap in the stamps (the law was not stepped) restarts the timing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.model import ICHI, IX, IY

FloatArray = NDArray[np.float64]

EPS_HINGE = 0.1  # width of the smooth hinge (units of a); a numerical constant, not a tuning
MAX_CENTRE_SPEED_M_S = 10.0  # orbit-centre motion taken as motion at most this fast (as LVFG)


def centre_velocity(centres_xy: FloatArray, ts_s: float) -> FloatArray:
    """The orbit centre's velocity (2,) over the horizon, ``(c_N - c_0) / (N Ts)``, capped at
    :data:`MAX_CENTRE_SPEED_M_S` (a faster "velocity" is an orbit jump, not motion)."""
    c = np.asarray(centres_xy, dtype=float)
    n = c.shape[0] - 1
    if n < 1:
        return np.zeros(2)
    v: FloatArray = (c[-1] - c[0]) / (n * ts_s)
    sp = float(np.hypot(v[0], v[1]))
    if not math.isfinite(sp):
        return np.zeros(2)
    if sp > MAX_CENTRE_SPEED_M_S:
        v = v * (MAX_CENTRE_SPEED_M_S / sp)
    return v


def circulation_ratio(x: Any, centre_x: Any, centre_y: Any, centre_vx: Any, centre_vy: Any,
                      r_d: Any, v0: float, lib: Any = math) -> Any:
    """``a`` (see the module doc) for a state vector ``x`` about a centre moving at
    ``(centre_vx, centre_vy)``; ``lib`` is ``math`` for floats or ``casadi`` for symbols."""
    rx, ry = x[IX] - centre_x, x[IY] - centre_y
    vx = v0 * lib.cos(x[ICHI]) - centre_vx
    vy = v0 * lib.sin(x[ICHI]) - centre_vy
    return math.sqrt(2.0) * (rx * vy - ry * vx) / (v0 * lib.sqrt(rx * rx + ry * ry + r_d * r_d))


def circulation_shortfall(a: Any, lib: Any = math) -> Any:
    """The smooth hinge ``(sqrt(a^2 + eps^2) - a) / 2`` of a circulation ratio."""
    return 0.5 * (lib.sqrt(a * a + EPS_HINGE**2) - a)


@dataclass(slots=True)
class CirculationMonitor:
    """Wrong-way detection with hysteresis on the measured state, one per UAV.

    ``update(stamp_s, a)`` returns True while a recovery is on. ``started`` is True on the
    tick a recovery begins (the caller re-initialises its warm start), ``recoveries`` counts
    them. ``max_gap_s``: a longer gap between stamps (or a stamp going back) restarts the
    timing, so time the law was not flying is never counted as wrong-way time.
    """

    wrong_way_s: float
    wrong_way_ratio: float
    max_gap_s: float
    active: bool = False
    started: bool = False
    recoveries: int = 0
    _stamp: float | None = None
    _wrong_s: float = 0.0
    _right_s: float = 0.0

    def __post_init__(self) -> None:
        for name in ("wrong_way_s", "wrong_way_ratio", "max_gap_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"circulation monitor {name} must be finite and > 0, got {v}")

    def reset(self) -> None:
        self.active = self.started = False
        self._stamp = None
        self._wrong_s = self._right_s = 0.0

    def update(self, stamp_s: float, a: float) -> bool:
        self.started = False
        if not (math.isfinite(stamp_s) and math.isfinite(a)):
            return self.active  # nothing learnt from a bad sample
        dt = 0.0 if self._stamp is None else stamp_s - self._stamp
        if dt < 0 or dt > self.max_gap_s:
            dt = 0.0
            self._wrong_s = self._right_s = 0.0
        self._stamp = stamp_s
        self._wrong_s = self._wrong_s + dt if a < -self.wrong_way_ratio else 0.0
        self._right_s = self._right_s + dt if a > self.wrong_way_ratio else 0.0
        eps = 1e-9  # sums of tick lengths in floating point
        if not self.active and self._wrong_s >= self.wrong_way_s - eps:
            self.active = self.started = True
            self.recoveries += 1
            self._right_s = 0.0
        elif self.active and self._right_s >= self.wrong_way_s - eps:
            self.active = False
            self._wrong_s = 0.0
        return self.active
