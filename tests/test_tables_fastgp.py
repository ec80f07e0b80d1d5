"""The tile GPs' faster inner loops (gcs_bridge.tables_gp_fast) against scikit-learn's own:
the same likelihood and gradient, the same optimum, bit-identical predictions."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gcs_bridge.tables_gp import KERNELS, make_gp
from gcs_bridge.tables_gp_fast import (
    FastLmlOptimizer,
    predict,
)


def _data(n: int = 120, d: int = 1, seed: int = 3) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    x = rng.uniform(-40.0, 40.0, (n, 2))
    # rough (a step) plus smooth, like an exact orbit field
    base = 40.0 + 8.0 * np.sin(x[:, 0] / 9.0) + 12.0 * (x[:, 1] > 5.0)
    y = base if d == 1 else np.column_stack([base, -0.5 * base + x[:, 0]])
    return x, y


@pytest.mark.parametrize("kind", KERNELS)
@pytest.mark.parametrize("d", [1, 2])
def test_likelihood_and_gradient_equal_sklearn(kind: str, d: int) -> None:
    x, y = _data(d=d)
    gp = make_gp(4.0, 80.0, 0, 0, kind).fit(x, y)
    opt = FastLmlOptimizer(x, y, kind)
    for theta in (gp.kernel.theta, gp.kernel_.theta + np.array([0.4, -0.3, 1.0]),
                  np.array([1.0, math.log(7.0), math.log(1e-3)])):
        lml, grad = gp.log_marginal_likelihood(theta, eval_gradient=True)
        f, g = opt.objective(theta)
        assert f == pytest.approx(-lml, rel=1e-10)
        np.testing.assert_allclose(g, -grad, rtol=1e-7, atol=1e-9 * max(1.0, abs(lml)))


def test_gradient_matches_finite_differences() -> None:
    x, y = _data(d=2)
    opt = FastLmlOptimizer(x, y, "matern15")
    theta = np.array([0.3, math.log(12.0), math.log(1e-2)])
    _, g = opt.objective(theta)
    for i in range(3):
        e = np.zeros(3)
        e[i] = 1e-6
        fd = (opt.objective(theta + e)[0] - opt.objective(theta - e)[0]) / 2e-6
        assert g[i] == pytest.approx(fd, rel=1e-5, abs=1e-6)


def test_not_positive_definite_is_refused_like_sklearn() -> None:
    x, y = _data(n=60)
    x[1] = x[0]  # a duplicate node, an almost constant kernel and no noise
    theta = np.array([30.0, math.log(1e7), math.log(1e-14)])
    gp = make_gp(4.0, 80.0, 0, 0, "rbf")
    gp.fit(x, y)
    lml, _ = gp.log_marginal_likelihood(theta, eval_gradient=True)
    f, g = FastLmlOptimizer(x, y, "rbf").objective(theta)
    if np.isfinite(lml):
        pytest.skip("this LAPACK factorises the matrix; nothing to refuse")
    assert f == math.inf and not g.any()


@pytest.mark.parametrize(("kind", "restarts"),
                         [("matern05", 0), ("matern15", 0), ("rbf", 0), ("matern05", 2)])
def test_optimizer_finds_sklearns_optimum(kind: str, restarts: int) -> None:
    x, y = _data(n=150, d=1 if kind != "matern15" else 2)
    ref = make_gp(4.0, 80.0, 5, restarts, kind).fit(x, y)
    opt = FastLmlOptimizer(x, y, kind)
    fast = make_gp(4.0, 80.0, 5, restarts, kind, optimizer=opt).fit(x, y)
    assert opt.evaluations > 3 * (restarts + 1)  # it really optimised
    np.testing.assert_allclose(fast.kernel_.theta, ref.kernel_.theta, atol=1e-3)
    assert fast.log_marginal_likelihood_value_ == pytest.approx(
        ref.log_marginal_likelihood_value_, rel=1e-7)


@pytest.mark.parametrize("kind", KERNELS)
@pytest.mark.parametrize("d", [1, 2])
def test_predict_is_bit_identical_to_sklearn(kind: str, d: int) -> None:
    x, y = _data(d=d)
    gp = make_gp(4.0, 80.0, 0, 0, kind).fit(x, y)
    q = np.random.default_rng(9).uniform(-50.0, 50.0, (700, 2))
    q[:5] = x[:5]  # at training nodes the std nearly vanishes (cancellation)
    m0, s0 = gp.predict(q, return_std=True)
    m1, s1 = predict(gp, q, return_std=True)
    assert m1.shape == m0.shape and s1.shape == s0.shape
    assert np.array_equal(m0, m1) and np.array_equal(s0, s1)
    assert np.array_equal(predict(gp, q), gp.predict(q))


def test_other_kernels_fall_back_to_sklearn() -> None:
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import RBF, Matern, WhiteKernel

    x, y = _data()
    q = np.random.default_rng(2).uniform(-40.0, 40.0, (50, 2))
    for kernel in (RBF([10.0, 20.0]) + WhiteKernel(1e-2),   # no constant, anisotropic
                   1.0 * Matern(10.0, nu=2.0) + WhiteKernel(1e-2)):  # a nu without a closed form
        gp = GaussianProcessRegressor(kernel, normalize_y=True, optimizer=None).fit(x, y)
        m0, s0 = gp.predict(q, return_std=True)
        m1, s1 = predict(gp, q, return_std=True)
        assert np.array_equal(m0, m1) and np.array_equal(s0, s1)


def _lattice_data(d: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Training nodes every 4 m (some missing, like masked nodes) and query cells every 1 m
    of one lattice, shifted off the origin like a tile's local frame."""
    rng = np.random.default_rng(4)
    gx, gy = np.meshgrid(np.arange(0.0, 64.0, 4.0), np.arange(0.0, 48.0, 4.0))
    nodes = np.column_stack([gx.ravel(), gy.ravel()])
    nodes = nodes[rng.random(len(nodes)) > 0.2] - np.array([31.7, 22.3])
    base = 40.0 + 8.0 * np.sin(nodes[:, 0] / 9.0) + 12.0 * (nodes[:, 1] > 1.0)
    y = base if d == 1 else np.column_stack([base, nodes[:, 0] - 0.3 * base])
    cx, cy = np.meshgrid(np.arange(-3.0, 66.0), np.arange(-2.0, 50.0))
    cells = np.column_stack([cx.ravel(), cy.ravel()]) - np.array([31.7, 22.3])
    return nodes, y, cells


@pytest.mark.parametrize("kind", KERNELS)
@pytest.mark.parametrize("d", [1, 2])
def test_lattice_kernel_equals_the_cdist_path(kind: str, d: int) -> None:
    x, y, cells = _lattice_data(d)
    gp = make_gp(4.0, 64.0, 0, 0, kind).fit(x, y)
    m0, s0 = predict(gp, cells, return_std=True)
    m1, s1 = predict(gp, cells, return_std=True, grid_m=1.0)
    assert not np.array_equal(m0, m1)  # really the other path (rounding differs)
    np.testing.assert_allclose(m1, m0, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(s1, s0, rtol=1e-6, atol=1e-9)  # std at nodes ~0: cancellation


def test_off_lattice_points_take_the_exact_path() -> None:
    x, y, cells = _lattice_data(1)
    gp = make_gp(4.0, 64.0, 0, 0, "matern05").fit(x, y)
    q = cells[:200] + np.array([0.25, 0.0])  # not on the 1 m lattice
    for grid in (1.0, 3.0):  # the queries lie on neither lattice
        m0, s0 = gp.predict(q, return_std=True)
        m1, s1 = predict(gp, q, return_std=True, grid_m=grid)
        assert np.array_equal(m0, m1) and np.array_equal(s0, s1)


@pytest.mark.parametrize("d", [1, 2])
def test_conditioning_keeps_theta_and_its_likelihood(d: int) -> None:
    from sklearn.gaussian_process import GaussianProcessRegressor

    from gcs_bridge.tables_gp_fast import fitted_log_marginal_likelihood, keep_theta

    x, y = _data(d=d)
    sub = make_gp(4.0, 80.0, 0, 0, "matern15").fit(x[:60], y[:60])
    ref = GaussianProcessRegressor(sub.kernel_, normalize_y=True, optimizer=None).fit(x, y)
    gp = GaussianProcessRegressor(sub.kernel_, normalize_y=True, optimizer=keep_theta).fit(x, y)
    assert np.array_equal(gp.kernel_.theta, sub.kernel_.theta)
    assert np.array_equal(gp.L_, ref.L_) and np.array_equal(gp.alpha_, ref.alpha_)
    assert fitted_log_marginal_likelihood(gp) == pytest.approx(
        ref.log_marginal_likelihood_value_, rel=1e-12)
