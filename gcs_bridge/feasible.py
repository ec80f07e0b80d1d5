"""The communication-feasible area X_CF of a convoy position (paper Section III.A, Eq. 3).

Built as the paper builds it: vertical cross-sections through the convoy at a fixed azimuth
step (``params.feasible.azimuth_step_deg``; ``360 / step`` half-planes, i.e. ``180 / step``
full sections), a 2-D visibility region with the range limit ``r_com_max_m`` in each, joined
into a 3-D area: a point belongs to it iff it lies within range and is visible in the
section of its azimuth (each section stands for the sector of half a step either side).
See ``docs/feasible.md`` for the choices (segment LOS, conservative sectors, low buildings).

:func:`exact_visible` is the exact reference: the open segment from the convoy antenna to the
point against every extruded footprint, plus the range limit.
"""

from __future__ import annotations

import functools
import itertools
import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
import shapely
from numpy.typing import NDArray
from shapely.geometry import Polygon

from companion.params import Params

from . import feasible_kernels as K
from .urban import UrbanMap

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

MODES = {"ray": K.MODE_RAY, "sector": K.MODE_SECTOR}


def n_sections(azimuth_step_deg: float) -> int:
    """Number of half-plane sections (two per full vertical cross-section) for a step."""
    return max(4, int(round(360.0 / azimuth_step_deg)))


@functools.lru_cache(maxsize=8)
def section_tables(n: int) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """cos/sin of the sector edges (2n) and of the section azimuths (n), computed once."""
    out = K.section_tables(n)
    for a in out:
        a.setflags(write=False)
    return out  # type: ignore[no-any-return]


def index_args(umap: UrbanMap) -> tuple:  # type: ignore[type-arg]
    """The edge index as kernel arguments (cell-ordered wall arrays, then the grid)."""
    ix = umap.index
    return (ix.cx0, ix.cy0, ix.cx1, ix.cy1, ix.cheight_m, ix.gx0, ix.gy0, ix.cell_m, ix.nx,
            ix.ny, ix.cell_start, ix.cell_edges)


def run_chunked(name: str, n: int, call: Any, workers: int) -> list[Any]:
    """Run ``call(lo, hi)`` (a ``nogil`` kernel call on rows lo:hi) over ``workers``
    threads in contiguous chunks; results in chunk order."""
    if workers <= 1 or n < 2:
        return [call(0, n)]
    bounds = np.linspace(0, n, min(int(workers), n) + 1).astype(int)
    with ThreadPoolExecutor(max_workers=len(bounds) - 1, thread_name_prefix=name) as pool:
        futs = [pool.submit(call, int(lo), int(hi)) for lo, hi in itertools.pairwise(bounds)]
        return [f.result() for f in futs]


def exact_visible(
    umap: UrbanMap, convoy_xyz: FloatArray, points_xyz: FloatArray, r_com_max_m: float,
    workers: int = 1,
) -> BoolArray:
    """Exact test: True where |p - c| <= r_com_max_m, p is not under a roof or the ground,
    and the open segment from ``convoy_xyz`` (the antenna) to ``p`` crosses no building.

    A convoy antenna inside a building (below its roof) sees nothing. ``workers`` > 1 splits
    large batches over that many threads (the kernel releases the GIL)."""
    c = np.asarray(convoy_xyz, dtype=float).reshape(3)
    pts = np.ascontiguousarray(np.asarray(points_xyz, dtype=float).reshape(-1, 3))
    if not np.all(np.isfinite(c)):
        raise ValueError(f"convoy position {c.tolist()} is not finite")
    out = np.zeros(len(pts), dtype=bool)
    if len(pts) == 0 or c[2] < umap.roof_above(c[None, :2])[0]:
        return out
    good = np.all(np.isfinite(pts), axis=1)
    roof = np.zeros(len(pts))
    roof[good] = umap.roof_above(pts[good, :2])
    safe = np.where(good[:, None], pts, 0.0)
    ix = index_args(umap)

    def call(lo: int, hi: int) -> Any:
        return K.visible_batch(c[0], c[1], c[2], np.ascontiguousarray(safe[lo:hi]),
                               np.ascontiguousarray(roof[lo:hi]), float(r_com_max_m), *ix)

    res = np.concatenate(run_chunked("exact-los", len(pts), call, workers if len(pts) > 2000 else 1))
    out[good] = res[good]
    return out


@dataclass(frozen=True, slots=True, eq=False)
class FeasibleArea:
    """X_CF for one convoy position: ``n`` azimuth sections with their blockers.

    ``blk_a_m`` / ``blk_h_m`` (n, k) hold, per section, the distance at which a building
    taller than the antenna is first met and its height (inf-padded, only the blockers not
    dominated by a nearer, taller one). ``inside_building`` is set when the convoy stands in
    a footprint (then the area is empty).
    """

    umap: UrbanMap
    convoy_xy_m: tuple[float, float]
    antenna_m: float
    r_com_max_m: float
    n: int
    mode: str
    blk_a_m: FloatArray
    blk_h_m: FloatArray
    inside_building: int

    @property
    def step_rad(self) -> float:
        return 2.0 * math.pi / self.n

    @property
    def azimuths_rad(self) -> FloatArray:
        return np.arange(self.n, dtype=np.float64) * self.step_rad

    @classmethod
    def build(
        cls, umap: UrbanMap, convoy_xy: FloatArray | tuple[float, float], params: Params,
        mode: str = "ray",
    ) -> FeasibleArea:
        """Sections about ``convoy_xy`` (street level; the antenna is
        ``params.feasible.convoy_antenna_height_m`` above it). ``mode``: ``"ray"`` (the
        paper's sampled azimuths, the default) or ``"sector"`` (conservative: every
        building anywhere in a section's sector counts, so above the antenna the area is a
        subset of the true one; :func:`gcs_bridge.orbit.desired_orbit` uses this)."""
        if mode not in MODES:
            raise ValueError(f"mode must be one of {sorted(MODES)}, got {mode!r}")
        xy = np.asarray(convoy_xy, dtype=float).reshape(2)
        if not np.all(np.isfinite(xy)):
            raise ValueError(f"convoy position {xy.tolist()} is not finite")
        fp = params.feasible
        n = n_sections(fp.azimuth_step_deg)
        za = fp.convoy_antenna_height_m
        inside = int(umap.building_at(xy[None])[0])
        if inside >= 0:
            empty = np.full((n, 1), np.inf)
            return cls(umap, (float(xy[0]), float(xy[1])), za, fp.r_com_max_m, n, mode,
                       np.zeros((n, 1)), empty, inside)
        ks, aa, hh = K.section_blockers(xy[0], xy[1], za, fp.r_com_max_m, n, MODES[mode],
                                        *section_tables(n), *index_args(umap))
        a, h = _pareto(ks, aa, hh, n)
        return cls(umap, (float(xy[0]), float(xy[1])), za, fp.r_com_max_m, n, mode, a, h, -1)

    # --- per-section visible distance -----------------------------------------------------
    def radii(self, h_m: float) -> FloatArray:
        """Visible horizontal distance per section at height ``h_m`` (the boundary radius)."""
        return self._rho(np.arange(self.n), np.full(self.n, float(h_m)))

    def _rho(self, k: NDArray[np.int64], z: FloatArray) -> FloatArray:
        dz = z - self.antenna_m
        rr = np.sqrt(np.clip(self.r_com_max_m**2 - dz**2, 0.0, None))
        if self.inside_building >= 0:
            return np.zeros_like(z)
        a = self.blk_a_m[k]
        with np.errstate(invalid="ignore", divide="ignore"):
            f = np.maximum(1.0, dz[:, None] / (self.blk_h_m[k] - self.antenna_m))
            lim = np.where(np.isfinite(a), a * f, np.inf).min(axis=1)
        out = np.asarray(np.minimum(rr, lim), dtype=np.float64)
        out[np.abs(dz) > self.r_com_max_m] = 0.0
        return out

    def contains(self, points_xyz: FloatArray) -> BoolArray:
        """Whether each (N, 3) point is in the area."""
        p = np.asarray(points_xyz, dtype=float).reshape(-1, 3)
        finite = np.all(np.isfinite(p), axis=1)
        p = np.where(finite[:, None], p, 0.0)
        cx, cy = self.convoy_xy_m
        dx, dy = p[:, 0] - cx, p[:, 1] - cy
        dz = p[:, 2] - self.antenna_m
        s = np.hypot(dx, dy)
        d = self.step_rad
        ang = np.arctan2(dy, dx)
        k = np.floor(ang / d + 0.5).astype(np.int64) % self.n
        rho = self._rho(k, p[:, 2])
        ok = (s <= rho) & (s * s + dz * dz <= self.r_com_max_m**2) & (p[:, 2] >= 0.0)
        ok &= finite
        if self.inside_building >= 0:
            ok[:] = False
        if ok.any():  # under the roof of a building lower than the antenna
            idx = np.flatnonzero(ok)
            ok[idx] &= p[idx, 2] >= self.umap.roof_above(p[idx, :2])
        return ok

    def boundary_points(self, h_m: float) -> FloatArray:
        """The discretised boundary of the cross-section at ``h_m``: one point per section,
        on its central azimuth, (n, 2). Their mean is the paper's orbit centre."""
        rho = self.radii(h_m)
        az = self.azimuths_rad
        cx, cy = self.convoy_xy_m
        return np.column_stack([cx + rho * np.cos(az), cy + rho * np.sin(az)])

    def cross_section_vertices(self, h_m: float) -> FloatArray:
        """Vertices (2n, 2) of the stepped star polygon: each section's sector at its radius
        (arcs replaced by chords, so the polygon lies inside the area)."""
        rho = self.radii(h_m)
        d = self.step_rad
        k = np.arange(self.n)
        ang = np.column_stack([(k - 0.5) * d, (k + 0.5) * d]).ravel()
        rr = np.repeat(rho, 2)
        cx, cy = self.convoy_xy_m
        return np.column_stack([cx + rr * np.cos(ang), cy + rr * np.sin(ang)])

    def vertical_section(self, azimuth_rad: float, ds_m: float = 0.5) -> tuple[FloatArray, FloatArray, FloatArray]:
        """The paper's 2-D section (Fig. 3a) nearest ``azimuth_rad``: horizontal distances
        ``s`` and, at each, the lowest and highest feasible heights (``floor > ceil`` where
        nothing is; the floor is 0 before the first building)."""
        k = int(np.floor(azimuth_rad / self.step_rad + 0.5)) % self.n
        s = np.arange(0.0, self.r_com_max_m + ds_m, ds_m)
        za = self.antenna_m
        ceil = za + np.sqrt(np.clip(self.r_com_max_m**2 - s**2, 0.0, None))
        a, h = self.blk_a_m[k], self.blk_h_m[k]
        live = np.isfinite(a)
        slope = np.zeros_like(s)
        for ak, hk in zip(a[live], h[live]):
            slope = np.where(s > ak, np.maximum(slope, (hk - za) / ak), slope)
        floor = np.where(slope > 0, za + s * slope, 0.0)
        if self.inside_building >= 0:
            floor = np.full_like(s, np.inf)
        return s, floor, ceil

    def cross_section(self, h_m: float) -> Polygon:
        """The horizontal cross-section X_CF^h as a shapely polygon (may be empty)."""
        v = self.cross_section_vertices(h_m)
        poly = Polygon(v)
        if not poly.is_valid:
            poly = shapely.make_valid(poly)
            if not isinstance(poly, Polygon):
                parts = [g for g in getattr(poly, "geoms", []) if isinstance(g, Polygon)]
                poly = max(parts, key=lambda g: g.area) if parts else Polygon()
        return poly


def _pareto(ks: NDArray[np.int64], aa: FloatArray, hh: FloatArray, n: int) -> tuple[FloatArray, FloatArray]:
    """Per section keep the blockers not dominated by a nearer-or-equal, taller-or-equal one."""
    if len(ks) == 0:
        return np.full((n, 1), np.inf), np.full((n, 1), np.inf)
    order = np.lexsort((-hh, aa, ks))
    ks, aa, hh = ks[order], aa[order], hh[order]
    # running max of height within each section: sections are sorted, so offset the key
    key = ks * 1e6 + hh
    run = np.maximum.accumulate(key)
    keep = key > np.r_[-np.inf, run[:-1]]
    ks, aa, hh = ks[keep], aa[keep], hh[keep]
    counts = np.bincount(ks, minlength=n)
    kmax = max(1, int(counts.max()))
    a = np.full((n, kmax), np.inf)
    h = np.full((n, kmax), np.inf)
    pos = np.arange(len(ks)) - np.repeat(np.r_[0, np.cumsum(counts)[:-1]], counts)
    a[ks, pos] = aa
    h[ks, pos] = hh
    return a, h
