"""The desired loiter orbit of a convoy position (paper Section III.B, Eq. 4).

h_d is the lowest height, from ``max(h_min_m, h_build_max + eps2_m)`` up in steps of
``params.feasible.height_step_m`` to ``h_max_m``, at which a circle of radius ``r_d_m`` about
the centre lies inside the horizontal cross-section of the feasible area. ``h_build_max`` is
the tallest building whose footprint comes within ``r_com_max_m`` (horizontally) of the
convoy, i.e. the tallest under the area's footprint. The centre is the mean of the
cross-section's boundary points (``params.orbit.centre = "mean"``, the paper) or the centre
of the largest inscribed circle (``"inscribed"``), which often allows a lower orbit.

Unlike the paper's test (boundary points only), the circle is checked against the whole
boundary (chords and radial steps of the section polygon), so it lies inside the area.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.datatypes import Orbit, OrbitLookup
from companion.params import Params

from . import feasible_kernels as K
from . import orbit_kernels
from .feasible import MODES, index_args, n_sections, run_chunked, section_tables
from .urban import UrbanMap

FloatArray = NDArray[np.float64]

# reason codes beyond the kernel's (OK, NO_HEIGHT, TOO_TALL)
INSIDE_BUILDING = 10
OUTSIDE_MAP = 11
NOT_FINITE = 12


@dataclass(frozen=True, slots=True)
class DesiredOrbit:
    """Centre (local ENU m), height above the street, radius; or ``ok=False`` and why."""

    centre_x_m: float
    centre_y_m: float
    height_m: float
    radius_m: float
    ok: bool
    reason: str = ""
    tallest_building_m: float = float("nan")

    def to_orbit(self) -> Orbit:
        if not self.ok:
            raise ValueError(f"no orbit: {self.reason}")
        return Orbit(self.centre_x_m, self.centre_y_m, self.height_m, self.radius_m)


@dataclass(frozen=True, slots=True, eq=False)
class DesiredOrbits:
    """Batched result of :func:`desired_orbits` (NaN where ``ok`` is False)."""

    convoy_xy_m: FloatArray
    centre_xy_m: FloatArray
    height_m: FloatArray
    radius_m: FloatArray
    ok: NDArray[np.bool_]
    reason_code: NDArray[np.int64]
    tallest_building_m: FloatArray
    params: Params

    def __len__(self) -> int:
        return len(self.ok)

    def reason(self, i: int) -> str:
        return _reason_text(int(self.reason_code[i]), self, i)

    def __getitem__(self, i: int) -> DesiredOrbit:
        return DesiredOrbit(
            float(self.centre_xy_m[i, 0]), float(self.centre_xy_m[i, 1]),
            float(self.height_m[i]), float(self.radius_m[i]), bool(self.ok[i]),
            self.reason(i), float(self.tallest_building_m[i]),
        )

    def __iter__(self) -> Iterator[DesiredOrbit]:
        return (self[i] for i in range(len(self)))


def _reason_text(code: int, res: DesiredOrbits, i: int) -> str:
    p = res.params
    x, y = res.convoy_xy_m[i]
    hb = res.tallest_building_m[i]
    if code == K.OK:
        return ""
    if code == INSIDE_BUILDING:
        return f"convoy position ({x:.1f}, {y:.1f}) is inside a building footprint"
    if code == OUTSIDE_MAP:
        return f"convoy position ({x:.1f}, {y:.1f}) is outside the map's bounds"
    if code == NOT_FINITE:
        return "convoy position is not finite"
    if code == K.TOO_TALL:
        return (f"tallest building in range {hb:.1f} m + eps2 {p.orbit.eps2_m:.1f} m is above "
                f"h_max {p.orbit.h_max_m:.1f} m (or out of communication range)")
    h0 = max(p.orbit.h_min_m, hb + p.orbit.eps2_m)
    return (f"no height from {h0:.1f} m to {p.orbit.h_max_m:.1f} m (range limit "
            f"{p.feasible.r_com_max_m:.0f} m) fits a circle of radius {p.orbit.r_d_m:.1f} m "
            f"in the feasible area")


def desired_orbits(
    umap: UrbanMap, xy: FloatArray, params: Params, workers: int = 1, mode: str = "sector",
    allow_outside: bool = False, progress: Callable[[int, int], None] | None = None,
    chunk: int = 20_000,
) -> DesiredOrbits:
    """Desired orbits for (N, 2) convoy positions (street level, local metres), split over
    ``workers`` threads (the kernel releases the GIL). Positions outside the map's bounds get ``ok=False`` unless
    ``allow_outside`` (the map knows no buildings there). ``progress(done, total)`` is
    called after every ``chunk`` positions (the work is chunked only when it is given)."""
    pts = np.ascontiguousarray(np.asarray(xy, dtype=float).reshape(-1, 2))
    n_pos = len(pts)
    code = np.zeros(n_pos, dtype=np.int64)
    finite = np.all(np.isfinite(pts), axis=1)
    code[~finite] = NOT_FINITE
    if not allow_outside:
        code[finite & ~umap.contains_xy(np.where(finite[:, None], pts, 0.0))] = OUTSIDE_MAP
    todo = np.flatnonzero(code == 0)
    if len(todo):
        inside = umap.building_at(pts[todo]) >= 0
        code[todo[inside]] = INSIDE_BUILDING
    skip = code != 0
    fp, op = params.feasible, params.orbit
    centre = K.CENTRE_INSCRIBED if op.centre == "inscribed" else K.CENTRE_MEAN
    safe = np.where(finite[:, None], pts, 0.0)
    rest = (
        fp.convoy_antenna_height_m, fp.r_com_max_m, n_sections(fp.azimuth_step_deg), MODES[mode],
        op.h_min_m, op.h_max_m, fp.height_step_m, op.eps2_m, op.r_d_m, centre,
        *section_tables(n_sections(fp.azimuth_step_deg)), *index_args(umap), umap.index.cell_hmax,
    )
    out = np.full((n_pos, 5), np.nan)
    kcode = np.zeros(n_pos, dtype=np.int64)
    step = chunk if progress is not None else max(n_pos, 1)
    for lo in range(0, n_pos, step):
        hi = min(lo + step, n_pos)

        def call(a: int, b: int, lo: int = lo) -> Any:
            return orbit_kernels.orbits_batch(np.ascontiguousarray(safe[lo + a:lo + b]),
                                              np.ascontiguousarray(skip[lo + a:lo + b]), *rest)

        parts = run_chunked("orbits", hi - lo, call, workers if hi - lo > 64 else 1)
        out[lo:hi] = np.concatenate([p_[0] for p_ in parts])
        kcode[lo:hi] = np.concatenate([p_[1] for p_ in parts])
        if progress is not None:
            progress(hi, n_pos)
    code = np.where(skip, code, kcode)
    ok = code == K.OK
    return DesiredOrbits(pts, out[:, :2], out[:, 2], out[:, 3], ok, code, out[:, 4], params)


def desired_orbit(
    umap: UrbanMap, convoy_xy: FloatArray | tuple[float, float], params: Params,
    mode: str = "sector",
) -> DesiredOrbit:
    """The desired orbit for one convoy position (see the module docstring)."""
    return desired_orbits(umap, np.asarray(convoy_xy, dtype=float).reshape(1, 2), params,
                          mode=mode)[0]


class ExactOrbitSource:
    """:class:`companion.datatypes.OrbitSource` computed from the map geometry directly
    (ground truth for the simulator; ``std_m`` is 0)."""

    def __init__(self, umap: UrbanMap, params: Params, workers: int = 1) -> None:
        self.umap = umap
        self.params = params
        self.workers = workers

    def lookup(self, xy_m: FloatArray) -> OrbitLookup:
        res = desired_orbits(self.umap, xy_m, self.params, workers=self.workers)
        h = np.where(res.ok, res.height_m, np.nan)
        c = np.where(res.ok[:, None], res.centre_xy_m, np.nan)
        return OrbitLookup(c, h, np.where(res.ok, 0.0, np.nan), res.ok.copy())
