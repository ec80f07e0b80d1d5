"""Climb preview: raise each stage's orbit height to what a climb-limited UAV needs now to
meet the orbit heights the convoy's path brings within the next ``climb_preview_s``.

Not in the paper. Its NMPC sees the orbit table at the predicted convoy positions of its
own horizon only (N = 6 stages, 3 s). In narrow streets the desired orbit height steps by
tens of metres within a second (a 75 m step at t = 27 s of Case 3 on the default map),
and with a climb limit of about 5 m/s (``[uav] gamma_max_rad`` at v0) a UAV that starts
climbing when the step enters its horizon arrives 10-15 s late, below the feasible area,
and both UAVs of the pair are out of communication at once (they fly the same height).

The preview looks up the orbits ``M = round(climb_preview_s / Ts)`` stages past the
horizon too (``GuidanceInput.ahead``), and the NMPC tracks, at stage k,

    h'_k = max( h_k,  max_{j = 1..M'} ( h_{k+j} - j Ts c ) )      (valid stages only)

with ``c = climb_preview_rate_m_s`` and the window running to the last looked-up stage
N + M. A UAV at h'_k that climbs at c from stage k is at or above every orbit height of
the window when it gets there. Heights only ever go up (a step down is flown as before),
and with M = 0 or no ``ahead`` the stage heights are unchanged (the paper's formulation).
Measured on held-out random street routes and on Table II: docs/guidance.md.

Pure numpy, no I/O.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from companion.datatypes import OrbitLookup

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


def preview_stages(ts_s: float, preview_s: float) -> int:
    """Stages looked up past the horizon for a preview of ``preview_s`` seconds."""
    if not (math.isfinite(ts_s) and ts_s > 0):
        raise ValueError(f"ts_s must be finite and > 0, got {ts_s}")
    if not (math.isfinite(preview_s) and preview_s >= 0):
        raise ValueError(f"climb preview must be finite and >= 0 s, got {preview_s}")
    return int(round(preview_s / ts_s))


def climb_preview(heights_m: FloatArray, ahead_m: FloatArray, ahead_valid: BoolArray,
                  climb_per_stage_m: float) -> FloatArray:
    """Stage heights (N+1,) raised for the orbit heights ahead.

    ``heights_m``: the horizon's stage heights (all finite: :func:`guidance.check_input`
    has filled invalid stages); ``ahead_m`` / ``ahead_valid``: the M stages past the
    horizon (invalid or non-finite ones are ignored); ``climb_per_stage_m`` = c Ts > 0.
    """
    h = np.asarray(heights_m, dtype=float)
    a = np.asarray(ahead_m, dtype=float)
    ok = np.asarray(ahead_valid, dtype=bool) & np.isfinite(a) & (a > 0)
    if h.ndim != 1 or a.shape != ok.shape or a.ndim != 1:
        raise ValueError(f"heights must be 1-D, ahead and its mask alike: {h.shape}, "
                         f"{a.shape}, {np.shape(ahead_valid)}")
    if not (math.isfinite(climb_per_stage_m) and climb_per_stage_m > 0):
        raise ValueError(f"climb per stage must be finite and > 0, got {climb_per_stage_m}")
    m = a.size
    if m == 0 or not np.all(np.isfinite(h)):
        return h.copy()
    allh = np.concatenate([h, np.where(ok, a, -np.inf)])
    n1 = h.size
    out = h.copy()
    drop = climb_per_stage_m * np.arange(1, m + 1, dtype=float)
    for k in range(n1):  # stage k sees stages k+1..k+M (always M of them: N+1+M looked up)
        out[k] = max(out[k], float(np.max(allh[k + 1 : k + 1 + m] - drop)))
    return out


def split_stages(lookup: OrbitLookup, n1: int) -> tuple[OrbitLookup, OrbitLookup | None]:
    """(the first ``n1`` stages, the rest or None) of a lookup at N+1+M stage positions."""
    def part(sl: slice) -> OrbitLookup:
        return OrbitLookup(centre_xy_m=np.asarray(lookup.centre_xy_m)[sl],
                           height_m=np.asarray(lookup.height_m)[sl],
                           std_m=np.asarray(lookup.std_m)[sl],
                           valid=np.asarray(lookup.valid)[sl])

    if np.asarray(lookup.height_m).shape[0] <= n1:
        return lookup, None
    return part(slice(0, n1)), part(slice(n1, None))


__all__ = ["climb_preview", "preview_stages", "split_stages"]
