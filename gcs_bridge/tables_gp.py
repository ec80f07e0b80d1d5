"""One Gaussian process per tile: the unit of work the local pool or Dask runs.

:func:`fit_tile` is a pure function of its :class:`TileTask` (arrays in, arrays out, fixed
random seed, BLAS limited to one thread), so the local process pool and a Dask cluster give
bit-identical tables. Kernel: ``C * k(l) + White`` with ``k`` the paper's squared
exponential (Eq. 5, ``"rbf"``) or a Matern (``"matern05"`` for the height and ``"matern15"``
for the centre offset by default: the exact orbit is rough, see ``docs/tables.md``), with
hyper-parameters by maximising the log marginal likelihood (Eq. 6, scikit-learn's L-BFGS-B,
``restarts`` extra random starts), targets normalised per output.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gcs_bridge.tables_gp_fast import (
    FastLmlOptimizer,
    fitted_log_marginal_likelihood,
    keep_theta,
)
from gcs_bridge.tables_gp_fast import predict as fast_predict

FloatArray = NDArray[np.float64]

#: fewer usable training nodes than this in a tile: no GP there (cells stay invalid unless a
#: neighbouring tile covers them)
MIN_TRAIN = 8


@dataclass(frozen=True, slots=True)
class TileTask:
    """Training data and prediction points of one tile, coordinates in the local frame."""

    index: int
    centre_xy_m: tuple[float, float]
    train_xy_m: FloatArray  # (n, 2), nodes that have an orbit
    train_height_m: FloatArray  # (n,)
    train_offset_m: FloatArray  # (n, 2) orbit centre - convoy position
    pred_xy_m: FloatArray  # (m, 2)
    train_step_m: float
    seed: int
    restarts: int = 0
    hyper_subset: int = 300
    std_step_m: float = 2.0  # RBF: predictive std on this lattice, bilinear between (0: exact)
    kernel_height: str = "matern05"  # one of KERNELS; KERNEL_HEIGHT
    kernel_centre: str = "matern15"  # KERNEL_CENTRE
    noise_floor: float = 1e-6  # lower bound of the (normalised) white-noise level
    grid_step_m: float = 0.0  # the cells' lattice (tabulated kernel, tables_gp_fast; 0: none)


@dataclass(frozen=True, slots=True)
class TileResult:
    index: int
    height_m: FloatArray  # (m,)
    height_std_m: FloatArray  # (m,)
    offset_m: FloatArray  # (m, 2)
    hyper: dict[str, Any] = field(default_factory=dict)
    fit_s: float = 0.0
    ok: bool = True
    reason: str = ""


#: stationary kernels a tile's GP may use: the paper's squared exponential ("rbf") and the
#: rougher Matern family (nu = 1/2, 3/2, 5/2), each times a constant plus white noise
KERNELS = ("rbf", "matern05", "matern15", "matern25")
#: the defaults, measured on Delfshaven (docs/benchmarks.md): the exact orbit is rough (it
#: jumps as side streets open), so the squared exponential over-smooths; Matern 1/2 (the
#: exponential kernel) fits the height best, Matern 3/2 the centre offset
KERNEL_HEIGHT = "matern05"
KERNEL_CENTRE = "matern15"


def _kernel(train_step_m: float, span_m: float, kind: str = "rbf", noise_floor: float = 1e-6) -> Any:
    from sklearn.gaussian_process.kernels import RBF, ConstantKernel, Matern, WhiteKernel

    l0, bounds = 4.0 * train_step_m, (0.5 * train_step_m, 4.0 * span_m)
    base: Any
    if kind == "rbf":
        base = RBF(length_scale=l0, length_scale_bounds=bounds)
    elif kind in KERNELS:
        base = Matern(length_scale=l0, length_scale_bounds=bounds, nu=int(kind[-2:]) / 10.0)
    else:
        raise ValueError(f"unknown GP kernel {kind!r} (one of {', '.join(KERNELS)})")
    noise0 = max(1e-2, noise_floor)
    return ConstantKernel(1.0, (1e-3, 1e3)) * base + WhiteKernel(noise0, (noise_floor, 1.0))


def _describe(gp: Any, kind: str) -> dict[str, Any]:
    k = gp.kernel_
    ymean = np.atleast_1d(gp._y_train_mean)
    ystd = np.atleast_1d(gp._y_train_std)
    return {
        "kernel": kind,
        "nu": None if kind == "rbf" else float(k.k1.k2.nu),  # Matern smoothness
        "signal_var": float(k.k1.k1.constant_value),
        "length_scale_m": float(k.k1.k2.length_scale),
        "noise_var": float(k.k2.noise_level),
        "y_mean": [float(v) for v in ymean],
        "y_std": [float(v) for v in ystd],
        "log_marginal_likelihood": float(gp.log_marginal_likelihood_value_),
    }


def make_gp(train_step_m: float, span_m: float, seed: int, restarts: int,
            kernel: str = "rbf", noise_floor: float = 1e-6, optimizer: Any = "fmin_l_bfgs_b") -> Any:
    """The regressor used for every tile (exposed so tests can reproduce a tile's GP).
    ``optimizer``: scikit-learn's default, or a :class:`~gcs_bridge.tables_gp_fast.
    FastLmlOptimizer` for the training data (what :func:`fit_gp` uses: same optimum)."""
    from sklearn.gaussian_process import GaussianProcessRegressor

    return GaussianProcessRegressor(
        kernel=_kernel(train_step_m, span_m, kernel, noise_floor),
        normalize_y=True,
        n_restarts_optimizer=restarts,
        random_state=seed,
        copy_X_train=False,
        optimizer=optimizer,
    )


def _fit(gp: Any, x: FloatArray, y: FloatArray) -> Any:
    from sklearn.exceptions import ConvergenceWarning

    with warnings.catch_warnings():
        # A hyper-parameter at its bound is expected (e.g. noise floor on exact data).
        warnings.simplefilter("ignore", ConvergenceWarning)
        gp.fit(x, y)
    return gp


def fit_gp(x: FloatArray, y: FloatArray, task: TileTask, seed: int, kernel: str = "rbf") -> Any:
    """Hyper-parameters by maximising the log marginal likelihood on a random subset of at
    most ``task.hyper_subset`` nodes (the O(n^3) optimiser loop), then the GP conditioned on
    all nodes with those hyper-parameters fixed (one Cholesky)."""
    from sklearn.gaussian_process import GaussianProcessRegressor

    span = float(np.ptp(x, axis=0).max()) + task.train_step_m
    xs, ys = x, y
    if len(x) > task.hyper_subset:
        pick = np.sort(np.random.default_rng(seed).choice(len(x), task.hyper_subset, replace=False))
        xs, ys = x[pick], y[pick]
    nf = task.noise_floor
    # L-BFGS-B as scikit-learn runs it, on a closed-form likelihood (tables_gp_fast)
    opt = FastLmlOptimizer(xs, ys, kernel)
    sub = _fit(make_gp(task.train_step_m, span, seed, task.restarts, kernel, nf, opt), xs, ys)
    if task.restarts == 0 and _at_bound(sub.kernel_):
        # the optimum sits on a bound: try random starts before accepting it
        sub = _fit(make_gp(task.train_step_m, span, seed, 3, kernel, nf, opt), xs, ys)
    if len(x) > task.hyper_subset:
        # keep_theta: no optimisation and no likelihood evaluation inside fit (optimizer=None
        # would evaluate it, one more kernel matrix and Cholesky); the value comes from the
        # fitted factor instead, the same number
        gp = GaussianProcessRegressor(
            kernel=sub.kernel_, normalize_y=True, optimizer=keep_theta, copy_X_train=False
        )
        gp = _fit(gp, x, y)
        gp.log_marginal_likelihood_value_ = fitted_log_marginal_likelihood(gp)
        return gp
    return sub


def _at_bound(kernel: Any) -> bool:
    """A suspicious optimum (log space; theta = [log C, log l, log noise]): signal variance
    on a bound, length scale on its lower bound, or noise on its upper bound. A length scale
    on its upper bound is a flat field, and noise at its floor is exact data: both fine."""
    theta, b = kernel.theta, kernel.bounds
    near_lo = np.abs(theta - b[:, 0]) < 0.01
    near_hi = np.abs(theta - b[:, 1]) < 0.01
    return bool(near_lo[0] or near_hi[0] or near_lo[1] or near_hi[2])


def predict_std(gp: Any, pts: FloatArray, step_m: float,
                origin: FloatArray | None = None, grid_m: float = 0.0) -> FloatArray:
    """GP predictive std at ``pts``: exact at the nodes of a ``step_m`` lattice anchored at
    ``origin`` (default: the points' lower-left corner) and bilinear between them (where
    the std is smooth on the scale of the kernel's length this saves ~3/4 of the O(n^2 m)
    triangular solves). ``step_m`` 0: exact at every point."""
    if step_m <= 0:
        return np.asarray(fast_predict(gp, pts, True, grid_m)[1], dtype=np.float64)
    o = pts.min(axis=0) if origin is None else np.asarray(origin, dtype=np.float64)
    g = (pts - o) / step_m
    i0 = np.floor(g + 1e-9).astype(np.int64)
    f = np.clip(g - i0, 0.0, 1.0)
    corners = np.concatenate([i0 + d for d in ((0, 0), (1, 0), (0, 1), (1, 1))])
    span = int(corners[:, 1].max()) + 1
    ukey, inv = np.unique(corners[:, 0] * span + corners[:, 1], return_inverse=True)
    uniq = np.column_stack([ukey // span, ukey % span])
    need = np.zeros(len(uniq), dtype=bool)
    inv = inv.reshape(4, len(pts))
    # a corner is needed only where its bilinear weight is non-zero
    wts = np.stack([(1 - f[:, 0]) * (1 - f[:, 1]), f[:, 0] * (1 - f[:, 1]),
                    (1 - f[:, 0]) * f[:, 1], f[:, 0] * f[:, 1]])
    need[inv[wts > 0]] = True
    vals = np.zeros(len(uniq))
    vals[need] = fast_predict(gp, o + step_m * uniq[need].astype(np.float64), True, grid_m)[1]
    return np.asarray(np.sum(wts * vals[inv], axis=0), dtype=np.float64)


#: the std lattice is kept only if, on a sample of cells, its 99th-percentile relative error
#: against the exact std is below this; otherwise the std is computed exactly at every cell
STD_LATTICE_TOL = 0.05
_STD_CHECK_CELLS = 256


def mean_and_std(gp: Any, pts: FloatArray, step_m: float, seed: int,
                 grid_m: float = 0.0) -> tuple[FloatArray, FloatArray, str]:
    """GP mean and predictive std at ``pts``. The std comes from the ``step_m`` lattice
    (:func:`predict_std`) if, on a seeded sample of the points, its 99th-percentile
    relative error against the exact std is under :data:`STD_LATTICE_TOL`; otherwise it is
    exact everywhere (one ``predict(return_std=True)`` for both). A GP that interpolates
    its data (noise at the floor, as a Matern GP on the exact orbits does) has an std that
    dips to ~0 at every training node, which a lattice cannot follow. Also returns how the
    std was computed, for the table header."""
    if step_m > 0 and len(pts):
        k = min(len(pts), _STD_CHECK_CELLS)
        pick = np.random.default_rng(seed).choice(len(pts), k, replace=False)
        lat = predict_std(gp, pts[pick], step_m, origin=pts.min(axis=0), grid_m=grid_m)
        exact = np.asarray(fast_predict(gp, pts[pick], True, grid_m)[1], dtype=np.float64)
        err = float(np.percentile(np.abs(lat - exact) / np.maximum(exact, 1e-12), 99))
        if err <= STD_LATTICE_TOL:
            return predict_chunked(gp, pts, grid_m=grid_m), predict_std(
                gp, pts, step_m, grid_m=grid_m), (
                f"{step_m:g} m lattice, bilinear (p99 error {err:.1%})")
        how = f"exact (a {step_m:g} m lattice missed by {err:.0%})"
    else:
        how = "exact"
    mean, std = predict_chunked(gp, pts, return_std=True, grid_m=grid_m)
    return mean, std, how


#: prediction points per block: the (block x n) cross-covariance stays in cache (~4 MB at
#: n = 900; 512 was 6 % cheaper than 2048, 1024 and 256) instead of ~100 MB per temporary
#: for a whole tile (same values, bit for bit: tested)
PREDICT_BLOCK = 512


def predict_chunked(gp: Any, pts: FloatArray, return_std: bool = False,
                    grid_m: float = 0.0) -> Any:
    """``gp.predict`` in blocks of :data:`PREDICT_BLOCK` points: the mean, or (mean, std)
    (by :func:`gcs_bridge.tables_gp_fast.predict`: the same numbers, fewer temporaries)."""
    parts = [fast_predict(gp, pts[a : a + PREDICT_BLOCK], return_std, grid_m)
             for a in range(0, len(pts), PREDICT_BLOCK)] or [gp.predict(pts, return_std=return_std)]
    if return_std:
        return (np.concatenate([np.asarray(p[0], dtype=np.float64) for p in parts]),
                np.concatenate([np.asarray(p[1], dtype=np.float64) for p in parts]))
    return np.concatenate([np.asarray(p, dtype=np.float64) for p in parts])


def fit_tile(task: TileTask) -> TileResult:
    """Fit the height GP and the centre-offset GP of one tile and predict at its points."""
    # Load sklearn (and scipy's own OpenBLAS) BEFORE limiting threads: threadpoolctl only
    # limits libraries already loaded, and a multi-threaded BLAS rounds differently.
    import sklearn.gaussian_process  # noqa: F401
    from threadpoolctl import threadpool_limits

    t0 = time.perf_counter()
    m = len(task.pred_xy_m)
    n = len(task.train_xy_m)
    if n < MIN_TRAIN or m == 0:
        nan = np.full(m, np.nan)
        return TileResult(
            task.index, nan, nan, np.full((m, 2), np.nan), ok=False,
            reason=f"{n} training nodes with an orbit (< {MIN_TRAIN})" if m else "no cells",
        )
    c = np.asarray(task.centre_xy_m, dtype=np.float64)
    x = task.train_xy_m - c
    xp = task.pred_xy_m - c
    with threadpool_limits(1):
        gp_h = fit_gp(x, task.train_height_m, task, task.seed, task.kernel_height)
        gp_c = fit_gp(x, task.train_offset_m, task, task.seed + 1, task.kernel_centre)
        h, s, std_how = mean_and_std(gp_h, xp, task.std_step_m, task.seed, task.grid_step_m)
        off = predict_chunked(gp_c, xp, grid_m=task.grid_step_m)
    hyper = {
        "n_train": n, "n_hyper": min(n, task.hyper_subset), "height_std": std_how,
        "height": _describe(gp_h, task.kernel_height),
        "centre_offset": _describe(gp_c, task.kernel_centre),
    }
    return TileResult(
        task.index,
        np.asarray(h, dtype=np.float64),
        np.asarray(s, dtype=np.float64),
        np.asarray(off, dtype=np.float64).reshape(m, 2),
        hyper=hyper,
        fit_s=time.perf_counter() - t0,
    )
