"""Faster inner loops for the tile GPs of :mod:`gcs_bridge.tables_gp`, same numbers.

scikit-learn's ``GaussianProcessRegressor`` stays the GP (fitting, conditioning, the fitted
state); two of its inner loops are replaced for the kernels the tables use (``C * k(l) +
White``, ``k`` an isotropic RBF or Matern 1/2, 3/2, 5/2), where its generic kernel algebra
builds one (n, n, 3) gradient array and several (m, n) temporaries per call:

- :class:`FastLmlOptimizer`, passed as the regressor's ``optimizer``: L-BFGS-B exactly as
  scikit-learn runs it (``scipy.optimize.minimize(method="L-BFGS-B", jac=True)`` from the
  same starts, the same restarts), on a log marginal likelihood (Eq. 6) and gradient
  computed in closed form from one distance vector. Same function as scikit-learn's to
  ~1e-12 (tested); ~3x cheaper per evaluation on 300 nodes.
- :func:`predict`: the posterior mean (and std) with scikit-learn's arithmetic step for step
  (``cdist`` of the scaled points, the kernel, ``K @ alpha``, the triangular solve), minus the
  constant-kernel, white-noise and sum temporaries; bit-identical to ``gp.predict`` (tested).
  Given the lattice that holds both the query points and the training nodes (``grid_m``:
  the table's 1 m cells and 4 m nodes), the cross-kernel is tabulated once per integer
  offset and gathered instead (equal to ~1e-15, ~5x cheaper than ``cdist`` + ``exp``).

Anything else (another kernel structure, an anisotropic length scale) falls back to
scikit-learn's own code.
"""

from __future__ import annotations

import math
import warnings
from typing import Any

import numpy as np
from numba import njit
from numpy.typing import NDArray
from scipy.linalg import cho_solve, cholesky, solve_triangular
from scipy.linalg.lapack import dpotri
from scipy.optimize import minimize
from scipy.spatial.distance import cdist, pdist, squareform

FloatArray = NDArray[np.float64]

_LOG_2PI = math.log(2.0 * math.pi)
#: scikit-learn's default ``alpha`` (added to the kernel diagonal while fitting)
_GPR_ALPHA = 1e-10


def _base(kernel: Any) -> tuple[float, Any, float] | None:
    """(signal variance, base kernel, noise) of ``C * k + White``, or None."""
    from sklearn.gaussian_process.kernels import (
        RBF,
        ConstantKernel,
        Matern,
        Product,
        Sum,
        WhiteKernel,
    )

    if not (isinstance(kernel, Sum) and isinstance(kernel.k1, Product)
            and isinstance(kernel.k2, WhiteKernel) and isinstance(kernel.k1.k1, ConstantKernel)):
        return None
    base = kernel.k1.k2
    if type(base) is Matern:
        if base.nu not in (0.5, 1.5, 2.5):
            return None
    elif type(base) is not RBF:
        return None
    if np.ndim(base.length_scale) != 0:
        return None
    return float(kernel.k1.k1.constant_value), base, float(kernel.k2.noise_level)


def kind_of(base: Any) -> str:
    """``"rbf"``, ``"matern05"``, ``"matern15"`` or ``"matern25"`` for a base kernel."""
    from sklearn.gaussian_process.kernels import RBF

    if type(base) is RBF:
        return "rbf"
    return {0.5: "matern05", 1.5: "matern15", 2.5: "matern25"}[float(base.nu)]


def _corr_and_grad(x: FloatArray, length: float, kind: str) -> tuple[FloatArray, FloatArray]:
    """Condensed correlation k(r) and its derivative with respect to log(length)."""
    if kind == "rbf":
        r2 = pdist(x / length, metric="sqeuclidean")
        k = np.exp(-0.5 * r2)
        return k, k * r2
    r = pdist(x / length, metric="euclidean")
    if kind == "matern05":
        k = np.exp(-r)
        return k, k * r
    if kind == "matern15":
        s = math.sqrt(3.0) * r
        e = np.exp(-s)
        return (1.0 + s) * e, s * s * e
    s = math.sqrt(5.0) * r  # matern25
    e = np.exp(-s)
    return (1.0 + s + s * s / 3.0) * e, (s * s / 3.0) * (1.0 + s) * e


def neg_log_marginal_likelihood(theta: FloatArray, x: FloatArray, y: FloatArray,
                                kind: str) -> tuple[float, FloatArray]:
    """Minus the log marginal likelihood of ``C * k(l) + White`` (theta = [log C, log l,
    log noise], scikit-learn's order) on normalised targets ``y`` (n,) or (n, d), and its
    gradient; (inf, 0) where the kernel matrix is not positive definite, as scikit-learn."""
    c, length, noise = (math.exp(float(v)) for v in theta)
    kc, gc = _corr_and_grad(x, length, kind)
    n = len(x)
    corr = squareform(kc)
    np.fill_diagonal(corr, 1.0)
    kmat = c * corr
    kmat[np.diag_indices_from(kmat)] += noise + _GPR_ALPHA
    yy = y[:, None] if y.ndim == 1 else y
    try:
        chol = cholesky(kmat, lower=True, check_finite=False)
    except np.linalg.LinAlgError:
        return math.inf, np.zeros(3)
    alpha = cho_solve((chol, True), yy, check_finite=False)
    d = yy.shape[1]
    lml = (-0.5 * float(np.einsum("ik,ik->", yy, alpha))
           - d * float(np.log(np.diag(chol)).sum()) - d * 0.5 * n * _LOG_2PI)
    inv, info = dpotri(chol, lower=1)  # K^-1 from the factor (lower triangle; upper is 0)
    if info != 0:
        return math.inf, np.zeros(3)
    w = alpha @ alpha.T
    w -= d * (inv + inv.T - np.diag(np.diag(inv)))
    grad = np.array([
        0.5 * c * float(np.einsum("ij,ij->", w, corr)),
        0.5 * c * float(np.einsum("ij,ij->", w, squareform(gc))),
        0.5 * noise * float(np.trace(w)),
    ])
    return -lml, -grad


class FastLmlOptimizer:
    """``optimizer`` for ``GaussianProcessRegressor``: L-BFGS-B as scikit-learn runs it, on
    :func:`neg_log_marginal_likelihood` of the training data given here (the regressor's
    own ``obj_func`` is not called). ``x`` as passed to ``fit``; ``y`` likewise (it is
    normalised here the way the regressor normalises it)."""

    def __init__(self, x: FloatArray, y: FloatArray, kind: str) -> None:
        from sklearn.preprocessing._data import _handle_zeros_in_scale

        y = np.asarray(y, dtype=np.float64)
        mean = np.mean(y, axis=0)
        std = _handle_zeros_in_scale(np.std(y, axis=0), copy=False)
        self.x = np.asarray(x, dtype=np.float64)
        self.y = (y - mean) / std
        self.kind = kind
        self.evaluations = 0

    def objective(self, theta: FloatArray) -> tuple[float, FloatArray]:
        self.evaluations += 1
        return neg_log_marginal_likelihood(theta, self.x, self.y, self.kind)

    def __call__(self, obj_func: Any, initial_theta: FloatArray,
                 bounds: FloatArray) -> tuple[FloatArray, float]:
        from sklearn.exceptions import ConvergenceWarning

        res = minimize(self.objective, initial_theta, method="L-BFGS-B", jac=True,
                       bounds=bounds)
        if res.status != 0:  # as sklearn's _check_optimize_result
            warnings.warn(f"lbfgs failed to converge (status={res.status}): {res.message}",
                          ConvergenceWarning, stacklevel=2)
        return res.x, float(res.fun)


def keep_theta(obj_func: Any, initial_theta: FloatArray,
               bounds: FloatArray) -> tuple[FloatArray, float]:
    """``optimizer`` that keeps the kernel's hyper-parameters without evaluating anything
    (set ``log_marginal_likelihood_value_`` from :func:`fitted_log_marginal_likelihood`)."""
    return np.asarray(initial_theta, dtype=np.float64), math.nan


def fitted_log_marginal_likelihood(gp: Any) -> float:
    """The log marginal likelihood of a fitted regressor at its hyper-parameters, from its
    Cholesky factor and weights (what ``gp.log_marginal_likelihood(theta)`` recomputes)."""
    y = gp.y_train_[:, None] if gp.y_train_.ndim == 1 else gp.y_train_
    alpha = gp.alpha_[:, None] if gp.alpha_.ndim == 1 else gp.alpha_
    n, d = (int(v) for v in y.shape)
    return (-0.5 * float(np.einsum("ik,ik->", y, alpha))
            - d * float(np.log(np.diag(gp.L_)).sum()) - d * 0.5 * n * _LOG_2PI)


@njit(cache=True, nogil=True)
def _gather(ix, iy, jx, jy, table, width, out):  # type: ignore[no-untyped-def]
    """out[a, b] = table[|ix[a] - jx[b]| * width + |iy[a] - jy[b]|]."""
    for a in range(ix.shape[0]):
        xa = ix[a]
        ya = iy[a]
        for b in range(jx.shape[0]):
            out[a, b] = table[abs(xa - jx[b]) * width + abs(ya - jy[b])]


#: lattice offsets further apart than this (per axis) are not tabulated
_MAX_TABLE = 2_000_000


def _on_lattice(p: FloatArray, origin: FloatArray, step: float) -> NDArray[np.int64] | None:
    q = (p - origin) / step
    r = np.rint(q)
    if not len(q) or float(np.max(np.abs(q - r))) > 1e-6:
        return None
    return r.astype(np.int64)


def _lattice_cross_kernel(x: FloatArray, xt: FloatArray, c: float, length: float, kind: str,
                          grid_m: float) -> FloatArray | None:
    """``C * k(x, xt)`` when every point of both sets lies on one square lattice of spacing
    ``grid_m`` (the table's cells and training nodes do): the distances then take only
    the values ``grid_m * hypot(i, j)`` for integer offsets, so the kernel is tabulated
    once per offset and gathered, instead of one ``exp`` per pair. Same values as the
    ``cdist`` path to ~1e-15 (rounding of the distance); None off the lattice."""
    i = _on_lattice(x, xt[0], grid_m)
    j = _on_lattice(xt, xt[0], grid_m) if i is not None else None
    if i is None or j is None:
        return None
    span = [int(max(i[:, k].max() - j[:, k].min(), j[:, k].max() - i[:, k].min())) + 1
            for k in (0, 1)]
    if span[0] * span[1] > _MAX_TABLE:
        return None
    ax, ay = np.meshgrid(np.arange(span[0]), np.arange(span[1]), indexing="ij")
    r = np.hypot(ax, ay) * (grid_m / length)
    if kind == "rbf":
        tab = np.exp(-0.5 * r * r)
    elif kind == "matern05":
        tab = np.exp(-r)
    elif kind == "matern15":
        r *= math.sqrt(3.0)
        tab = (1.0 + r) * np.exp(-r)
    else:
        r *= math.sqrt(5.0)
        tab = (1.0 + r + r**2 / 3.0) * np.exp(-r)
    tab *= c
    out = np.empty((len(x), len(xt)))
    _gather(np.ascontiguousarray(i[:, 0]), np.ascontiguousarray(i[:, 1]),
            np.ascontiguousarray(j[:, 0]), np.ascontiguousarray(j[:, 1]),
            np.ascontiguousarray(tab.ravel()), span[1], out)
    return out


def predict(gp: Any, x: FloatArray, return_std: bool = False, grid_m: float = 0.0) -> Any:
    """``gp.predict(x, return_std=...)`` for a fitted regressor, bit for bit, cheaper for
    ``C * k + White`` kernels (:func:`_base`); other kernels go to ``gp.predict``. With
    ``grid_m`` > 0, points and training nodes on one lattice of that spacing take the
    tabulated kernel (:func:`_lattice_cross_kernel`: ~5x cheaper than ``cdist`` and
    ``exp``, equal to ~1e-15 instead of bit for bit)."""
    parts = _base(gp.kernel_)
    if parts is None:
        return gp.predict(x, return_std=return_std)
    c, base, noise = parts
    length = float(np.squeeze(base.length_scale))
    kind = kind_of(base)
    x = np.asarray(x, dtype=np.float64)
    xt = np.asarray(gp.X_train_, dtype=np.float64)
    kt = _lattice_cross_kernel(x, xt, c, length, kind, grid_m) if grid_m > 0 else None
    if kt is None:
        kt = _cross_kernel(x, xt, c, length, kind)
    mean = kt @ gp.alpha_
    mean = gp._y_train_std * mean + gp._y_train_mean
    if mean.ndim > 1 and mean.shape[1] == 1:
        mean = np.squeeze(mean, axis=1)
    if not return_std:
        return mean
    v = solve_triangular(gp.L_, kt.T, lower=True, check_finite=False)
    var = np.full(len(x), c) * np.ones(len(x)) + np.full(len(x), noise)
    var -= np.einsum("ij,ji->i", v.T, v)
    var[var < 0] = 0.0
    var = np.outer(var, gp._y_train_std**2).reshape(*var.shape, -1)
    if var.shape[1] == 1:
        var = np.squeeze(var, axis=1)
    return mean, np.sqrt(var)


def _cross_kernel(x: FloatArray, xt: FloatArray, c: float, length: float, kind: str) -> FloatArray:
    """``C * k(x, xt)`` as scikit-learn computes it (``cdist`` of the scaled points), in
    place where scikit-learn allocates (same operations, so the same bits)."""
    if kind == "rbf":
        kt = cdist(x / length, xt / length, metric="sqeuclidean")
        kt *= -0.5
        np.exp(kt, out=kt)
    else:
        kt = cdist(x / length, xt / length, metric="euclidean")
        if kind == "matern05":
            np.negative(kt, out=kt)
            np.exp(kt, out=kt)
        elif kind == "matern15":
            kt *= math.sqrt(3.0)
            e = np.negative(kt)
            np.exp(e, out=e)
            kt += 1.0
            kt *= e
        else:
            kt *= math.sqrt(5.0)
            e = np.negative(kt)
            np.exp(e, out=e)
            kt = (1.0 + kt + kt**2 / 3.0) * e
    kt *= c
    return np.asarray(kt, dtype=np.float64)
