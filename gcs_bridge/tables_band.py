"""The exact-near-facades layer of an orbit table (``[tables] exact_band_m`` > 0).

Within a few metres of a facade the exact desired orbit jumps by metres when the convoy
moves 25 cm (``docs/tables.md``, "Is that roughness the city's or the sampling's?"), and
no GP trained on the 4 m grid follows it. With ``exact_band_m`` > 0 the table is written on
a finer grid (``exact_step_m``, 0.5 m): every cell whose distance to a facade is under the
band holds the **exact** orbit of the cell (``gcs_bridge.orbit.desired_orbits``, the numba
kernels on ``workers`` threads), every other cell the GP prediction of the ``grid_step_m``
grid, interpolated bilinearly. The std of an exact cell is the **local spread** of the
table's heights: the largest absolute height difference to its valid 3 x 3 neighbours
(``std_mode = "max"``) or their RMS difference (``"rms"``), so that k x std buys the
height a position between the cell and its neighbours may need.

With ``exact_jump_m`` > 0 the band also takes every fine cell whose nearest 4 m training
node sits next to an exact-orbit height jump above it (``jump_nodes``): jumps away from
facades, e.g. the height floor stepping as a tall building enters the range.

Distance to a facade: Euclidean distance transform of the building raster on the fine grid
(padded by the band, so buildings just outside a sub-area count), minus half a step: the
distance from the cell centre to the nearest building cell's edge, to within half a step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

STD_MODES = ("max", "rms")
#: fine cells per building test (``UrbanMap.building_at`` on 2.9 M points at once peaked at
#: ~700 MB)
INSIDE_CHUNK = 200_000


@dataclass(frozen=True, slots=True)
class FineLayer:
    """Table arrays on the fine grid (ny, nx[, 2]) and what the band did."""

    height_m: FloatArray
    height_std_m: FloatArray
    centre_offset_m: FloatArray
    valid: BoolArray
    info: dict[str, Any]


def subdivision(grid_step_m: float, exact_step_m: float) -> int:
    """How many fine cells per GP cell along an axis; ValueError unless an integer >= 1."""
    if not (math.isfinite(exact_step_m) and exact_step_m > 0):
        raise ValueError(f"exact_step_m must be > 0, got {exact_step_m}")
    r = grid_step_m / exact_step_m
    n = int(round(r))
    if n < 1 or abs(r - n) > 1e-9:
        raise ValueError(f"grid_step_m ({grid_step_m:g}) must be an integer multiple of "
                         f"exact_step_m ({exact_step_m:g})")
    return n


def upsample(a: NDArray[Any], valid: BoolArray, r: int, nyf: int, nxf: int) -> FloatArray:
    """Bilinear interpolation of the GP grid array ``a`` (ny, nx[, d]) onto a grid ``r``
    times finer with the same origin, over the valid nodes only (weights renormalised);
    NaN where no corner with a positive weight is valid."""
    ny, nx = valid.shape

    def axis(nf: int, n: int) -> tuple[NDArray[np.intp], NDArray[np.intp], FloatArray]:
        k = np.arange(nf)
        i0 = np.minimum(k // r, n - 1)
        t = np.where(k // r < n - 1, (k % r) / r, 0.0)
        return i0, np.minimum(i0 + 1, n - 1), t

    i0, i1, ty = axis(nyf, ny)
    j0, j1, tx = axis(nxf, nx)
    extra = a.shape[2:]
    num = np.zeros((nyf, nxf, *extra))
    den = np.zeros((nyf, nxf))
    for ii, wy in ((i0, 1.0 - ty), (i1, ty)):
        for jj, wx in ((j0, 1.0 - tx), (j1, tx)):
            w = np.outer(wy, wx) * valid[np.ix_(ii, jj)]
            v = np.nan_to_num(a[np.ix_(ii, jj)])
            den += w
            num += (w[..., None] * v) if extra else w * v
    den_safe = np.where(den > 0, den, 1.0)
    out = num / (den_safe[..., None] if extra else den_safe)
    out[den <= 0] = np.nan
    return np.asarray(out)


def facade_distance(inside_fn: Any, x0: float, y0: float, step: float, nxf: int, nyf: int,
                    band_m: float) -> tuple[FloatArray, BoolArray]:
    """(distance to the nearest facade, inside a building) per fine cell (nyf, nxf)."""
    from scipy import ndimage

    pad = int(math.ceil(band_m / step)) + 1
    xs = x0 + step * np.arange(-pad, nxf + pad)
    ys = y0 + step * np.arange(-pad, nyf + pad)
    gx, gy = np.meshgrid(xs, ys)
    pts = np.column_stack([gx.ravel(), gy.ravel()])
    inside = np.zeros(len(pts), dtype=bool)
    for a in range(0, len(pts), INSIDE_CHUNK):  # building_at's temporaries stay ~50 MB
        inside[a : a + INSIDE_CHUNK] = np.asarray(inside_fn(pts[a : a + INSIDE_CHUNK]), dtype=bool)
    inside = inside.reshape(gx.shape)
    if inside.any():
        dist = np.asarray(ndimage.distance_transform_edt(~inside, sampling=step)) - 0.5 * step
        dist = np.maximum(dist, 0.0)
    else:
        dist = np.full(inside.shape, np.inf)
    crop = (slice(pad, pad + nyf), slice(pad, pad + nxf))
    return dist[crop], inside[crop]


def local_spread(h: FloatArray, valid: BoolArray, mode: str) -> FloatArray:
    """Per cell: the max (``"max"``) or RMS (``"rms"``) absolute height difference to its
    valid 3 x 3 neighbours (0 without any)."""
    ny, nx = h.shape
    hp = np.pad(np.where(valid, h, np.nan), 1, constant_values=np.nan)
    acc = np.zeros((ny, nx))
    cnt = np.zeros((ny, nx))
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            if di == 0 and dj == 0:
                continue
            d = hp[1 + di : 1 + di + ny, 1 + dj : 1 + dj + nx] - h
            ok = np.isfinite(d)
            d = np.where(ok, np.abs(d), 0.0)
            if mode == "max":
                acc = np.maximum(acc, d)
            else:
                acc += d * d
            cnt += ok
    if mode == "max":
        return acc
    return np.asarray(np.sqrt(acc / np.maximum(cnt, 1.0)))


def jump_nodes(height_m: FloatArray, offset_m: FloatArray, ok: BoolArray,
               jump_m: float, dilate: int = 1, centre: bool = False) -> BoolArray:
    """Training nodes (ny, nx) next to an exact-orbit jump (``[tables] exact_jump_m``): both
    nodes of every 8-neighbour pair with orbits whose heights (with ``centre``: or centre
    offsets, Euclidean) differ by more than ``jump_m``, dilated by ``dilate`` nodes so both
    sides of the jump are covered. All False when ``jump_m`` <= 0. The build uses the
    height only: with the centre offset too, 10 m marks 2.7 x as many nodes off the facade
    band (on Delfshaven) and the build took 87 s (``docs/tables.md``)."""
    from scipy import ndimage

    ny, nx = ok.shape
    mark = np.zeros((ny, nx), dtype=bool)
    if jump_m <= 0:
        return mark
    for di, dj in ((0, 1), (1, 0), (1, 1), (1, -1)):
        a = (slice(0, ny - di), slice(max(0, -dj), nx - max(0, dj)))
        b = (slice(di, ny), slice(max(0, dj), nx - max(0, -dj)))
        both = ok[a] & ok[b]
        dh = np.abs(np.nan_to_num(height_m[a]) - np.nan_to_num(height_m[b]))
        do = np.hypot(*np.moveaxis(np.nan_to_num(offset_m[a]) - np.nan_to_num(offset_m[b]),
                                   -1, 0))
        j = both & ((dh > jump_m) | (centre & (do > jump_m)))
        mark[a] |= j
        mark[b] |= j
    if dilate > 0:
        mark = ndimage.binary_dilation(mark, structure=np.ones((3, 3), dtype=bool),
                                       iterations=dilate)
    return np.asarray(mark)


@dataclass(frozen=True, slots=True)
class BandPlan:
    """The fine grid's facade distances and the band cells whose exact orbits are needed."""

    dist_m: FloatArray  # (nyf, nxf)
    inside: BoolArray  # (nyf, nxf)
    iy: NDArray[np.intp]
    jx: NDArray[np.intp]
    xy_m: FloatArray  # (n, 2) the band cells' positions
    r: int  # fine cells per GP cell along an axis


def _nearest(nf: int, n: int, r: int) -> NDArray[np.intp]:
    return np.minimum((np.arange(nf) + r // 2) // r, n - 1)


def plan_band(inside_fn: Any, *, x0: float, y0: float, grid_step_m: float,
              exact_step_m: float, band_m: float, nxf: int, nyf: int,
              candidate: BoolArray, jump: BoolArray | None = None,
              train_step_m: float = 4.0) -> BandPlan:
    """Which fine cells get an exact orbit: outside buildings, within ``band_m`` of a
    facade or nearest to a ``jump`` training node (``jump_nodes``, on the
    ``train_step_m`` grid from (x0, y0)), and whose nearest GP cell is a candidate
    (``candidate`` (ny, nx): its training node has an orbit). Known before the GP tiles
    run, so the orbits can run alongside."""
    r = subdivision(grid_step_m, exact_step_m)
    ny, nx = candidate.shape
    dist, inside = facade_distance(inside_fn, x0, y0, exact_step_m, nxf, nyf, band_m)
    band = candidate[np.ix_(_nearest(nyf, ny, r), _nearest(nxf, nx, r))] & ~inside
    near = dist < band_m
    if jump is not None and jump.any():
        nty, ntx = jump.shape
        ti = np.clip(np.rint(np.arange(nyf) * exact_step_m / train_step_m).astype(np.intp),
                     0, nty - 1)
        tj = np.clip(np.rint(np.arange(nxf) * exact_step_m / train_step_m).astype(np.intp),
                     0, ntx - 1)
        near |= jump[np.ix_(ti, tj)]
    band &= near
    iy, jx = np.nonzero(band)
    xy = np.column_stack([x0 + exact_step_m * jx, y0 + exact_step_m * iy])
    return BandPlan(dist, inside, iy, jx, xy, r)


def finish_band(plan: BandPlan, ex: Any, *, grid_step_m: float, exact_step_m: float,
                band_m: float, height_m: FloatArray, height_std_m: FloatArray,
                centre_offset_m: FloatArray, valid: BoolArray, h_min_m: float,
                h_max_m: float, std_mode: str = "max") -> FineLayer:
    """The fine table from the GP arrays on the ``grid_step_m`` grid (ny, nx[, 2]),
    interpolated, and the exact orbits ``ex`` (``ExactOrbits`` of ``plan.xy_m``)."""
    if std_mode not in STD_MODES:
        raise ValueError(f"unknown band std mode {std_mode!r} (one of {', '.join(STD_MODES)})")
    r = plan.r
    ny, nx = valid.shape
    nyf, nxf = plan.inside.shape
    # validity: the nearest GP cell's (its training node has an orbit, a tile covered it)
    valid_f = valid[np.ix_(_nearest(nyf, ny, r), _nearest(nxf, nx, r))] & ~plan.inside
    h = upsample(height_m, valid, r, nyf, nxf)
    std = upsample(height_std_m, valid, r, nyf, nxf)
    off = upsample(centre_offset_m, valid, r, nyf, nxf)
    iy, jx = plan.iy, plan.jx
    ok = np.asarray(ex.ok, dtype=bool) & valid_f[iy, jx]
    exact = np.zeros((nyf, nxf), dtype=bool)
    exact[iy[ok], jx[ok]] = True
    h[iy[ok], jx[ok]] = np.clip(ex.height_m[ok], h_min_m, h_max_m)
    off[iy[ok], jx[ok]] = ex.centre_xy_m[ok] - plan.xy_m[ok]
    # a band cell without an orbit of its own is masked (no orbit there: never made up)
    no_orbit = ~np.asarray(ex.ok, dtype=bool)
    valid_f[iy[no_orbit], jx[no_orbit]] = False
    spread = local_spread(h, valid_f, std_mode)
    std[exact] = spread[exact]
    nan = ~valid_f
    h[nan] = np.nan
    std[nan] = np.nan
    off[nan] = np.nan
    info = {
        "band_m": band_m, "step_m": exact_step_m, "gp_step_m": grid_step_m,
        "n_band_cells": int(len(iy)), "n_exact_ok": int(ok.sum()),
        "n_band_masked": int(no_orbit.sum()),
        "std": f"{std_mode} |height difference| to the valid 3 x 3 neighbours (exact cells)",
        "outside_band": "GP prediction of the gp_step_m grid, bilinear over valid nodes",
        "facade_distance": "EDT of the building raster on the fine grid minus half a step",
    }
    return FineLayer(h, std, off, valid_f, info)

