"""Build orbit tables on the ground: exact orbits on a training grid -> one GP per tile ->
blended predictions on the fine grid -> ``companion.orbit_table.write_table``.

The pipeline (Section III.C of the paper; ``docs/tables.md``):

1. Training grid every ``params.tables.train_step_m`` (4 m) over the map bounds; the exact
   desired orbit at each node (``gcs_bridge.orbit.desired_orbits``). Nodes inside a building
   or without an orbit are masked: never trained on.
2. Fine grid every ``grid_step_m`` (1 m). A cell is a candidate when it is outside every
   building and its nearest training node has an orbit; other cells are invalid.
3. Overlapping square tiles (``tile_size_m``, at least ``tile_overlap_m`` overlap); one GP for
   the height and one for the centre offset per tile (``gcs_bridge.tables_gp.fit_tile``;
   Matern kernels by default, ``kernel_height`` / ``kernel_centre`` choose), run
   in-process, on a local process pool (``workers``) or on Dask (``dask`` address).
4. Blending at the seams: partition-of-unity weights (smoothstep ramps across each overlap),
   mean = weighted mean, variance = the mixture variance (so seam disagreement shows as std).
   Results are combined in tile order, so every executor gives the same table.
5. With ``[tables] exact_band_m`` > 0 (``gcs_bridge.tables_band``): the table is written on
   the ``exact_step_m`` grid, holding the exact orbit of every cell within the band of a
   facade (computed on a thread while the tiles run; std = the local spread of the exact
   orbits) and the GP, interpolated bilinearly, elsewhere. With ``exact_jump_m`` > 0 the
   cells next to a training-grid height jump above it join that band (``jump_nodes``).
"""

from __future__ import annotations

import math
import multiprocessing
import sys
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.orbit_table import GridSpec, table_params_hash, write_table
from companion.params import Params
from gcs_bridge.tables_band import (
    STD_MODES,
    BandPlan,
    finish_band,
    jump_nodes,
    plan_band,
    subdivision,
)
from gcs_bridge.tables_gp import (
    KERNEL_CENTRE,
    KERNEL_HEIGHT,
    KERNELS,
    TileResult,
    TileTask,
    fit_tile,
)

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


_KERNEL_NAMES = {"rbf": "RBF", "matern05": "Matern(nu=0.5)", "matern15": "Matern(nu=1.5)",
                 "matern25": "Matern(nu=2.5)"}


class TablesError(RuntimeError):
    """A table build cannot go on (bad area, unreachable cluster, nothing to train on)."""


@dataclass(frozen=True, slots=True)
class ExactOrbits:
    """Exact desired orbits for N convoy positions; fields are NaN where ``ok`` is False."""

    centre_xy_m: FloatArray
    height_m: FloatArray
    ok: BoolArray


OrbitFn = Callable[[FloatArray], ExactOrbits]
InsideFn = Callable[[FloatArray], BoolArray]


@dataclass(frozen=True, slots=True)
class TileGeom:
    index: int
    x0: float
    y0: float
    x1: float
    y1: float
    ramp_m: tuple[float, float, float, float]  # overlap on the left, bottom, right, top (0: none)


@dataclass(slots=True)
class BuildReport:
    path: Path
    n_train: int
    n_train_ok: int
    n_cells: int
    n_valid: int
    n_tiles: int
    tiles_failed: list[str] = field(default_factory=list)
    timings_s: dict[str, float] = field(default_factory=dict)
    executor: str = "local"

    def as_dict(self) -> dict[str, Any]:
        return {
            "path": str(self.path),
            "n_train": self.n_train,
            "n_train_ok": self.n_train_ok,
            "n_cells": self.n_cells,
            "n_valid": self.n_valid,
            "n_tiles": self.n_tiles,
            "tiles_failed": self.tiles_failed,
            "timings_s": {k: round(v, 3) for k, v in self.timings_s.items()},
            "executor": self.executor,
        }


# ---------------------------------------------------------------------------- geometry
def axis_nodes(a: float, b: float, step: float) -> FloatArray:
    """Nodes a, a + step, ... up to b (inclusive within 1e-9 step)."""
    n = int(math.floor((b - a) / step + 1e-9)) + 1
    return a + step * np.arange(n, dtype=np.float64)


def _axis_tiles(a: float, b: float, size: float, overlap: float) -> list[tuple[float, float]]:
    length = b - a
    if length <= size:
        return [(a, b)]
    n = math.ceil((length - overlap) / (size - overlap))
    stride = (length - size) / (n - 1)
    return [(a + k * stride, a + k * stride + size) for k in range(n)]


def tile_layout(bounds: tuple[float, float, float, float], size: float, overlap: float) -> list[TileGeom]:
    """Square tiles of ``size`` covering ``bounds``, neighbours overlapping by >= ``overlap``."""
    x0, y0, x1, y1 = bounds
    xs = _axis_tiles(x0, x1, size, overlap)
    ys = _axis_tiles(y0, y1, size, overlap)
    out: list[TileGeom] = []
    for j, (ya, yb) in enumerate(ys):
        for i, (xa, xb) in enumerate(xs):
            left = xs[i - 1][1] - xa if i > 0 else 0.0
            right = xb - xs[i + 1][0] if i + 1 < len(xs) else 0.0
            bottom = ys[j - 1][1] - ya if j > 0 else 0.0
            top = yb - ys[j + 1][0] if j + 1 < len(ys) else 0.0
            out.append(TileGeom(len(out), xa, ya, xb, yb, (left, bottom, right, top)))
    return out


def _smoothstep(u: FloatArray) -> FloatArray:
    u = np.clip(u, 0.0, 1.0)
    return np.asarray(u * u * (3.0 - 2.0 * u))


def blend_weight(tile: TileGeom, xy: FloatArray) -> FloatArray:
    """Partition-of-unity weight of ``tile`` at points inside it (ramps across overlaps)."""
    left, bottom, right, top = tile.ramp_m
    w = np.ones(len(xy))
    for ramp, d in (
        (left, xy[:, 0] - tile.x0),
        (right, tile.x1 - xy[:, 0]),
        (bottom, xy[:, 1] - tile.y0),
        (top, tile.y1 - xy[:, 1]),
    ):
        if ramp > 0:
            w *= _smoothstep(d / ramp)
    return w


# ---------------------------------------------------------------------------- executors
def _run_tiles(
    tasks: list[TileTask], workers: int, dask: str | None, dask_timeout_s: float = 10.0
) -> Iterator[TileResult]:
    """Yield tile results in completion order."""
    if dask:
        yield from _run_dask(tasks, dask, dask_timeout_s)
    elif workers <= 1 or len(tasks) <= 1:
        for t in tasks:
            yield fit_tile(t)
    else:
        from concurrent.futures import ProcessPoolExecutor, as_completed
        from concurrent.futures.process import BrokenProcessPool

        # spawn: the parent may run numba/OpenMP threads, which fork does not survive
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_warm) as pool:
            futs = [pool.submit(fit_tile, t) for t in tasks]
            try:
                for f in as_completed(futs):
                    yield f.result()
            except BrokenProcessPool as exc:
                raise TablesError(f"a GP worker process died ({exc}); out of memory? "
                                  "try fewer --workers") from exc


def _warm() -> None:
    import sklearn.gaussian_process  # noqa: F401  (import once per worker, before the clock)


def _run_dask(tasks: list[TileTask], address: str, timeout_s: float) -> Iterator[TileResult]:
    if not address.startswith(("tcp://", "tls://", "inproc://")):
        raise TablesError(f"--dask wants a scheduler address like tcp://HOST:PORT, got {address!r}")
    import distributed

    client_cls: Any = distributed.Client
    as_completed: Any = distributed.as_completed
    try:
        client = client_cls(address, timeout=timeout_s)
    except (OSError, TimeoutError) as exc:
        raise TablesError(f"cannot reach the Dask scheduler at {address} ({exc})") from exc
    try:
        futs = client.map(fit_tile, tasks, pure=False)
        for f in as_completed(futs):
            yield f.result()
    finally:
        client.close()


def _progress(total: int, desc: str, enabled: bool) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="tile" if "tile" in desc else "pt",
                disable=not enabled, file=sys.stderr, dynamic_ncols=True, mininterval=0.5)


# ---------------------------------------------------------------------------- build
def exact_orbits_chunked(orbit_fn: OrbitFn, xy: FloatArray, progress: bool,
                         chunk: int = 2000,
                         on_chunk: Callable[[int], None] | None = None) -> ExactOrbits:
    """Call ``orbit_fn`` in chunks (for the progress bar, or ``on_chunk(n_done)`` from
    another thread); NaN where not ok."""
    n = len(xy)
    centre = np.full((n, 2), np.nan)
    height = np.full(n, np.nan)
    ok = np.zeros(n, dtype=bool)
    with _progress(n, "exact orbits", progress) as bar:
        for a in range(0, n, chunk):
            r = orbit_fn(xy[a : a + chunk])
            good = np.asarray(r.ok, dtype=bool) & np.isfinite(r.height_m)
            good &= np.isfinite(r.centre_xy_m).all(axis=1)
            centre[a : a + chunk][good] = r.centre_xy_m[good]
            height[a : a + chunk][good] = r.height_m[good]
            ok[a : a + chunk] = good
            bar.update(len(r.ok))
            if on_chunk is not None:
                on_chunk(a + len(r.ok))
    return ExactOrbits(centre, height, ok)


def _wait_with_progress(fut: Any, counts: dict[str, int], desc: str, enabled: bool) -> None:
    """Show a bar while a background job (``counts``: total, done) finishes, so a build
    never sits silent after the GP tiles' bar is full."""
    if fut.done() or not enabled:
        return
    with _progress(counts.get("total", 0), desc, enabled) as bar:
        while not fut.done():
            bar.total = counts.get("total", 0)
            bar.update(counts.get("done", 0) - bar.n)
            try:
                fut.result(timeout=0.5)
            except TimeoutError:
                continue
            except Exception:  # the caller's result() raises it
                return
        bar.update(counts.get("done", 0) - bar.n)


def build_from_function(
    orbit_fn: OrbitFn,
    bounds: tuple[float, float, float, float],
    params: Params,
    out: str | Path,
    *,
    map_hash: str,
    inside_fn: InsideFn | None = None,
    workers: int = 1,
    dask: str | None = None,
    progress: bool = True,
    restarts: int = 0,
    hyper_subset: int = 300,
    dask_timeout_s: float = 10.0,
    meta: dict[str, Any] | None = None,
    kernel_height: str = KERNEL_HEIGHT,
    kernel_centre: str = KERNEL_CENTRE,
    noise_floor: float = 1e-6,
    band_std: str = "max",
) -> BuildReport:
    """Build a table for the convoy area ``bounds`` from any exact-orbit function."""
    tp = params.tables
    x0, y0, x1, y1 = (float(v) for v in bounds)
    if not (x1 > x0 and y1 > y0) or not all(math.isfinite(v) for v in (x0, y0, x1, y1)):
        raise TablesError(f"empty or invalid area {bounds}")
    if workers < 1:
        raise TablesError(f"--workers must be >= 1, got {workers}")
    if not (math.isfinite(noise_floor) and 0 < noise_floor < 1):
        raise TablesError(f"noise_floor must be in (0, 1), got {noise_floor}")
    for kind in (kernel_height, kernel_centre):
        if kind not in KERNELS:
            raise TablesError(f"unknown GP kernel {kind!r} (one of {', '.join(KERNELS)})")
    if band_std not in STD_MODES:
        raise TablesError(f"unknown band std {band_std!r} (one of {', '.join(STD_MODES)})")
    use_band = tp.exact_band_m > 0 or tp.exact_jump_m > 0
    if use_band:
        try:
            subdivision(tp.grid_step_m, tp.exact_step_m)
        except ValueError as exc:
            raise TablesError(f"[tables] exact band: {exc}") from exc
    t_start = time.perf_counter()
    timings: dict[str, float] = {}
    inside = inside_fn or (lambda p: np.zeros(len(p), dtype=bool))

    # 1. training grid and exact orbits (nodes inside buildings are not even computed)
    txs, tys = axis_nodes(x0, x1, tp.train_step_m), axis_nodes(y0, y1, tp.train_step_m)
    tgx, tgy = np.meshgrid(txs, tys)
    train_xy = np.column_stack([tgx.ravel(), tgy.ravel()])
    street = ~np.asarray(inside(train_xy), dtype=bool)
    exact = exact_orbits_chunked(orbit_fn, train_xy[street], progress)
    t_ok = np.zeros(len(train_xy), dtype=bool)
    t_ok[street] = exact.ok
    t_h = np.full(len(train_xy), np.nan)
    t_h[street] = exact.height_m
    t_off = np.full((len(train_xy), 2), np.nan)
    t_off[street] = exact.centre_xy_m - train_xy[street]
    timings["exact_orbits"] = time.perf_counter() - t_start
    if not t_ok.any():
        raise TablesError("no training position has an orbit: nothing to learn")

    # 2. fine grid and candidate cells
    t1 = time.perf_counter()
    grid = GridSpec(x0, y0, tp.grid_step_m, *(len(axis_nodes(a, b, tp.grid_step_m))
                                              for a, b in ((x0, x1), (y0, y1))))
    fxs, fys = grid.node_xy()
    fgx, fgy = np.meshgrid(fxs, fys)
    cell_xy = np.column_stack([fgx.ravel(), fgy.ravel()])
    jx = np.clip(np.rint((cell_xy[:, 0] - x0) / tp.train_step_m).astype(np.intp), 0, len(txs) - 1)
    iy = np.clip(np.rint((cell_xy[:, 1] - y0) / tp.train_step_m).astype(np.intp), 0, len(tys) - 1)
    cand = t_ok[iy * len(txs) + jx]
    cand[cand] = ~np.asarray(inside(cell_xy[cand]), dtype=bool)
    timings["grid"] = time.perf_counter() - t1

    # 2b. the exact band (tables_band): its cells are known now, so their exact orbits run
    # on a thread alongside the GP tiles (the numba kernels release the GIL; the pool's
    # processes leave part of the 2 cores idle at the tiles' stragglers)
    band_pool, band_fut = None, None
    band_counts: dict[str, int] = {}  # total, done: for the bar after the GP tiles
    if use_band:
        fine = _fine_grid(x0, y0, x1, y1, tp.exact_step_m)
        t_shape = (len(tys), len(txs))
        jump = jump_nodes(t_h.reshape(t_shape), t_off.reshape(*t_shape, 2),
                          t_ok.reshape(t_shape), tp.exact_jump_m)

        def band_work() -> tuple[BandPlan, ExactOrbits]:
            plan = plan_band(inside, x0=x0, y0=y0, grid_step_m=tp.grid_step_m,
                             exact_step_m=tp.exact_step_m, band_m=tp.exact_band_m,
                             nxf=fine.nx, nyf=fine.ny, candidate=cand.reshape(grid.ny, grid.nx),
                             jump=jump, train_step_m=tp.train_step_m)
            band_counts["total"] = len(plan.xy_m)
            return plan, exact_orbits_chunked(
                orbit_fn, plan.xy_m, False,
                on_chunk=lambda n: band_counts.__setitem__("done", n))

        band_pool = ThreadPoolExecutor(1, thread_name_prefix="exact-band")
        band_fut = band_pool.submit(band_work)

    # 3. tiles
    t2 = time.perf_counter()
    tiles = tile_layout((x0, y0, x1, y1), tp.tile_size_m, tp.tile_overlap_m)
    tasks: list[TileTask] = []
    cells_of: list[NDArray[np.intp]] = []
    eps = 1e-9
    for tg in tiles:
        tin = (t_ok & (train_xy[:, 0] >= tg.x0 - eps) & (train_xy[:, 0] <= tg.x1 + eps)
               & (train_xy[:, 1] >= tg.y0 - eps) & (train_xy[:, 1] <= tg.y1 + eps))
        cin = np.flatnonzero(cand & (cell_xy[:, 0] >= tg.x0 - eps) & (cell_xy[:, 0] <= tg.x1 + eps)
                             & (cell_xy[:, 1] >= tg.y0 - eps) & (cell_xy[:, 1] <= tg.y1 + eps))
        cells_of.append(cin)
        tasks.append(TileTask(
            index=tg.index,
            centre_xy_m=(0.5 * (tg.x0 + tg.x1), 0.5 * (tg.y0 + tg.y1)),
            train_xy_m=train_xy[tin], train_height_m=t_h[tin], train_offset_m=t_off[tin],
            pred_xy_m=cell_xy[cin], train_step_m=tp.train_step_m,
            seed=1000 + 2 * tg.index, restarts=restarts, hyper_subset=hyper_subset,
            kernel_height=kernel_height, kernel_centre=kernel_centre, noise_floor=noise_floor,
            grid_step_m=tp.grid_step_m,
        ))

    # 4. fit, then blend in tile order (a reorder buffer keeps it executor-independent)
    n_cells = len(cell_xy)
    sw = np.zeros(n_cells)
    swh = np.zeros(n_cells)
    sw2 = np.zeros(n_cells)
    swo = np.zeros((n_cells, 2))
    hyper: list[dict[str, Any]] = []
    failed: list[str] = []
    try:
        _fit_and_blend(tasks, tiles, cells_of, cell_xy, workers, dask, dask_timeout_s, progress,
                       (sw, swh, sw2, swo), hyper, failed)
    finally:
        if band_pool is not None:
            band_pool.shutdown(wait=False, cancel_futures=True)
    timings["gp"] = time.perf_counter() - t2

    t3 = time.perf_counter()
    valid = cand & (sw > 1e-12)
    wsafe = np.where(valid, sw, 1.0)
    h = swh / wsafe
    std = np.sqrt(np.maximum(sw2 / wsafe - h * h, 0.0))
    off = swo / wsafe[:, None]
    h = np.clip(h, params.orbit.h_min_m, params.orbit.h_max_m)
    shape = (grid.ny, grid.nx)
    h2, std2, off2, valid2 = (h.reshape(shape), std.reshape(shape), off.reshape(*shape, 2),
                              valid.reshape(shape))
    band_info: dict[str, Any] | None = None
    if band_fut is not None:  # exact orbits near facades (tables_band)
        t4 = time.perf_counter()
        _wait_with_progress(band_fut, band_counts, "exact orbits near facades/jumps", progress)
        plan, band_exact = band_fut.result()
        layer = finish_band(
            plan, band_exact, grid_step_m=tp.grid_step_m, exact_step_m=tp.exact_step_m,
            band_m=tp.exact_band_m, height_m=h2, height_std_m=std2, centre_offset_m=off2,
            valid=valid2, h_min_m=params.orbit.h_min_m, h_max_m=params.orbit.h_max_m,
            std_mode=band_std)
        grid = _fine_grid(x0, y0, x1, y1, tp.exact_step_m)
        h2, std2, off2, valid2 = layer.height_m, layer.height_std_m, layer.centre_offset_m, \
            layer.valid
        band_info = layer.info
        band_info["jump_m"] = tp.exact_jump_m
        band_info["n_jump_nodes"] = int(jump.sum())
        timings["exact_band_after_gp"] = time.perf_counter() - t4
        t3 = time.perf_counter()
    gp_info = {
        "kernel": f"ConstantKernel * {_KERNEL_NAMES[kernel_height]} + WhiteKernel for the "
                  f"height, ConstantKernel * {_KERNEL_NAMES[kernel_centre]} + WhiteKernel for the "
                  "centre offset (sklearn GaussianProcessRegressor, normalize_y, L-BFGS-B on "
                  "the log marginal likelihood)",
        "kernel_height": kernel_height,
        "kernel_centre": kernel_centre,
        "noise_floor": noise_floor,
        "restarts": restarts,
        "train_step_m": tp.train_step_m,
        "tile_size_m": tp.tile_size_m,
        "tile_overlap_m": tp.tile_overlap_m,
        "blend": "smoothstep partition of unity; std = mixture std",
        "tiles": hyper,
    }
    if band_info is not None:
        gp_info["exact_band"] = band_info
    path = write_table(
        out, grid=grid,
        centre_offset_m=off2, height_m=h2, height_std_m=std2, valid=valid2,
        map_hash=map_hash, params_hash=table_params_hash(params),
        height_inflate_std=tp.height_inflate_std, gp=gp_info,
        meta={"area_m": [x0, y0, x1, y1], "n_train": int(len(train_xy)),
              "n_train_ok": int(t_ok.sum()), "params_source": params.source,
              "orbit_radius_m": params.orbit.r_d_m,
              "built_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), **(meta or {})},
    )
    timings["write"] = time.perf_counter() - t3
    timings["total"] = time.perf_counter() - t_start
    return BuildReport(
        path=path, n_train=len(train_xy), n_train_ok=int(t_ok.sum()),
        n_cells=int(valid2.size), n_valid=int(valid2.sum()), n_tiles=len(tiles), tiles_failed=failed, timings_s=timings,
        executor=f"dask {dask}" if dask else (f"pool x{workers}" if workers > 1 else "in-process"),
    )


def _fine_grid(x0: float, y0: float, x1: float, y1: float, step: float) -> GridSpec:
    return GridSpec(x0, y0, step, len(axis_nodes(x0, x1, step)), len(axis_nodes(y0, y1, step)))


def _fit_and_blend(tasks: list[TileTask], tiles: list[TileGeom],
                   cells_of: list[NDArray[np.intp]], cell_xy: FloatArray, workers: int,
                   dask: str | None, dask_timeout_s: float, progress: bool,
                   acc: tuple[FloatArray, FloatArray, FloatArray, FloatArray],
                   hyper: list[dict[str, Any]], failed: list[str]) -> None:
    """Run the tiles and blend their results into ``acc`` (sum of weights, of weighted
    means, of weighted second moments, of weighted offsets) in tile order."""
    sw, swh, sw2, swo = acc
    pending: dict[int, TileResult] = {}
    nxt = 0
    with _progress(len(tasks), "GP tiles", progress) as bar:
        for res in _run_tiles(tasks, workers, dask, dask_timeout_s):
            pending[res.index] = res
            bar.update(1)
            while nxt in pending:
                r = pending.pop(nxt)
                tg, cin = tiles[nxt], cells_of[nxt]
                info = {"tile": nxt, "bounds_m": [tg.x0, tg.y0, tg.x1, tg.y1],
                        "fit_s": round(r.fit_s, 3), **r.hyper}
                if r.ok:
                    w = blend_weight(tg, cell_xy[cin])
                    sw[cin] += w
                    swh[cin] += w * r.height_m
                    sw2[cin] += w * (r.height_std_m ** 2 + r.height_m ** 2)
                    swo[cin] += w[:, None] * r.offset_m
                elif len(cin):
                    failed.append(f"tile {nxt}: {r.reason}")
                    info["skipped"] = r.reason
                hyper.append(info)
                nxt += 1


def map_orbit_fn(umap: Any, params: Params, workers: int = 1) -> OrbitFn:
    """The exact desired orbits of ``gcs_bridge.orbit`` as an :data:`OrbitFn`."""
    from gcs_bridge.orbit import desired_orbits

    def fn(xy: FloatArray) -> ExactOrbits:
        r = desired_orbits(umap, xy, params, workers=workers)
        return ExactOrbits(np.asarray(r.centre_xy_m), np.asarray(r.height_m), np.asarray(r.ok))

    return fn


def build_table(
    umap: Any,
    params: Params,
    out: str | Path,
    *,
    area: tuple[float, float, float, float] | None = None,
    workers: int = 1,
    dask: str | None = None,
    progress: bool = True,
    restarts: int = 0,
    hyper_subset: int = 300,
    kernel_height: str = KERNEL_HEIGHT,
    kernel_centre: str = KERNEL_CENTRE,
    noise_floor: float = 1e-6,
    band_std: str = "max",
) -> BuildReport:
    """Build the orbit table of ``umap`` (``gcs_bridge.urban.UrbanMap``) over its bounds or
    over the sub-``area`` (x0, y0, x1, y1) of it."""
    bounds = tuple(float(v) for v in umap.bounds)
    if area is not None:
        a = tuple(float(v) for v in area)
        lo = (max(a[0], bounds[0]), max(a[1], bounds[1]))
        hi = (min(a[2], bounds[2]), min(a[3], bounds[3]))
        if not (hi[0] > lo[0] and hi[1] > lo[1]):
            raise TablesError(f"area {area} does not overlap the map's bounds {bounds}")
        bounds = (lo[0], lo[1], hi[0], hi[1])
    return build_from_function(
        map_orbit_fn(umap, params, workers), bounds, params, out,  # type: ignore[arg-type]
        map_hash=umap.map_hash,
        inside_fn=lambda p: np.asarray(umap.building_at(p) >= 0),
        workers=workers, dask=dask, progress=progress, restarts=restarts,
        hyper_subset=hyper_subset, kernel_height=kernel_height, kernel_centre=kernel_centre,
        noise_floor=noise_floor, band_std=band_std, meta=_map_meta(umap),
    )


def _map_meta(umap: Any) -> dict[str, Any]:
    """What the board needs to know of the map: its WGS84 origin (so ``relay-companion run``
    needs no ``--origin``), and where it came from."""
    meta: dict[str, Any] = {"map_source": str(getattr(umap, "source", "")),
                            "n_buildings": len(umap.buildings)}
    if umap.origin is not None:
        o = umap.origin
        meta["origin"] = {"lat_deg": o.lat_deg, "lon_deg": o.lon_deg, "alt_m": o.alt_m}
    return meta
