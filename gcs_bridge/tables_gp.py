"""One Gaussian process per tile: the unit of work the local pool or Dask runs.

:func:`fit_tile` is a pure function of its :class:`TileTask` (arrays in, arrays out, fixed
random seed, BLAS limited to one thread), so the local process pool and a Dask cluster give
bit-identical tables. Kernel (the paper's Eq. 5 plus noise): ``C * RBF(l) + White``, with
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
    std_step_m: float = 2.0  # predictive std on this lattice, bilinear in between (0: exact)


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


def _kernel(train_step_m: float, span_m: float) -> Any:
    from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

    return ConstantKernel(1.0, (1e-3, 1e3)) * RBF(
        length_scale=4.0 * train_step_m, length_scale_bounds=(0.5 * train_step_m, 4.0 * span_m)
    ) + WhiteKernel(1e-2, (1e-6, 1.0))


def _describe(gp: Any) -> dict[str, Any]:
    k = gp.kernel_
    ymean = np.atleast_1d(gp._y_train_mean)
    ystd = np.atleast_1d(gp._y_train_std)
    return {
        "signal_var": float(k.k1.k1.constant_value),
        "length_scale_m": float(k.k1.k2.length_scale),
        "noise_var": float(k.k2.noise_level),
        "y_mean": [float(v) for v in ymean],
        "y_std": [float(v) for v in ystd],
        "log_marginal_likelihood": float(gp.log_marginal_likelihood_value_),
    }


def make_gp(train_step_m: float, span_m: float, seed: int, restarts: int) -> Any:
    """The regressor used for every tile (exposed so tests can reproduce a tile's GP)."""
    from sklearn.gaussian_process import GaussianProcessRegressor

    return GaussianProcessRegressor(
        kernel=_kernel(train_step_m, span_m),
        normalize_y=True,
        n_restarts_optimizer=restarts,
        random_state=seed,
        copy_X_train=False,
    )


def _fit(gp: Any, x: FloatArray, y: FloatArray) -> Any:
    from sklearn.exceptions import ConvergenceWarning

    with warnings.catch_warnings():
        # A hyper-parameter at its bound is expected (e.g. noise floor on exact data).
        warnings.simplefilter("ignore", ConvergenceWarning)
        gp.fit(x, y)
    return gp


def fit_gp(x: FloatArray, y: FloatArray, task: TileTask, seed: int) -> Any:
    """Hyper-parameters by maximising the log marginal likelihood on a random subset of at
    most ``task.hyper_subset`` nodes (the O(n^3) optimiser loop), then the GP conditioned on
    all nodes with those hyper-parameters fixed (one Cholesky)."""
    from sklearn.gaussian_process import GaussianProcessRegressor

    span = float(np.ptp(x, axis=0).max()) + task.train_step_m
    xs, ys = x, y
    if len(x) > task.hyper_subset:
        pick = np.sort(np.random.default_rng(seed).choice(len(x), task.hyper_subset, replace=False))
        xs, ys = x[pick], y[pick]
    sub = _fit(make_gp(task.train_step_m, span, seed, task.restarts), xs, ys)
    if task.restarts == 0 and _at_bound(sub.kernel_):
        # the optimum sits on a bound: try random starts before accepting it
        sub = _fit(make_gp(task.train_step_m, span, seed, 3), xs, ys)
    if len(x) > task.hyper_subset:
        gp = GaussianProcessRegressor(
            kernel=sub.kernel_, normalize_y=True, optimizer=None, copy_X_train=False
        )
        gp = _fit(gp, x, y)
        gp.log_marginal_likelihood_value_ = gp.log_marginal_likelihood(gp.kernel_.theta)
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


def predict_std(gp: Any, pts: FloatArray, step_m: float) -> FloatArray:
    """GP predictive std at ``pts``: exact at the nodes of a ``step_m`` lattice anchored at
    the points' lower-left corner and bilinear between them (the std is smooth on the scale
    of the kernel's length; this saves ~3/4 of the O(n^2 m) triangular solves). ``step_m``
    0: exact at every point."""
    if step_m <= 0:
        return np.asarray(gp.predict(pts, return_std=True)[1], dtype=np.float64)
    o = pts.min(axis=0)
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
    vals[need] = gp.predict(o + step_m * uniq[need].astype(np.float64), return_std=True)[1]
    return np.asarray(np.sum(wts * vals[inv], axis=0), dtype=np.float64)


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
        gp_h = fit_gp(x, task.train_height_m, task, task.seed)
        gp_c = fit_gp(x, task.train_offset_m, task, task.seed + 1)
        h = gp_h.predict(xp)
        s = predict_std(gp_h, xp, task.std_step_m)
        off = gp_c.predict(xp)
    hyper = {
        "n_train": n, "n_hyper": min(n, task.hyper_subset),
        "height": _describe(gp_h), "centre_offset": _describe(gp_c),
    }
    return TileResult(
        task.index,
        np.asarray(h, dtype=np.float64),
        np.asarray(s, dtype=np.float64),
        np.asarray(off, dtype=np.float64).reshape(m, 2),
        hyper=hyper,
        fit_s=time.perf_counter() - t0,
    )
