"""The UAV model (Eq. 10/11): numpy and CasADi agree, derivatives match finite differences."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from companion.datatypes import VehicleState
from companion.model import (
    INTEGRATORS,
    NU,
    NX,
    clamp_controls,
    discrete_step,
    rk4_step,
    rollout,
    state_vector,
    vehicle_state,
    xdot,
)

X = np.array([12.0, -7.0, 55.0, 0.7, 0.05, 18.5, 0.25, -0.03])
U = np.array([23.0, 0.4, 0.1])


def _fine(x: np.ndarray, u: np.ndarray, uav, t: float, n: int = 2000) -> np.ndarray:
    for _ in range(n):
        x = rk4_step(x, u, uav, t / n)
    return x


def test_xdot_is_the_time_derivative_of_the_flow(params) -> None:
    # Eq. (10) against a central finite difference of the finely integrated trajectory
    h = 1e-4
    fwd = _fine(X, U, params.uav, h, 10)
    # backward flow: integrate with negative time step
    bwd = X.copy()
    for _ in range(10):
        bwd = rk4_step(bwd, U, params.uav, -h / 10)
    fd = (fwd - bwd) / (2 * h)
    np.testing.assert_allclose(xdot(X, U, params.uav), fd, rtol=1e-6, atol=1e-6)


def test_known_values(params) -> None:
    f = xdot(X, U, params.uav)
    v, chi, gam = X[5], X[3], X[4]
    assert f[0] == pytest.approx(v * np.cos(chi) * np.cos(gam))
    assert f[2] == pytest.approx(v * np.sin(gam))
    assert f[3] == pytest.approx(X[6]) and f[4] == pytest.approx(X[7])
    assert f[5] == pytest.approx((U[0] - v) * 3.0)


@pytest.mark.parametrize("method", INTEGRATORS)
def test_casadi_and_numpy_agree_and_jacobian_matches_fd(params, method) -> None:
    xs, us = ca.SX.sym("x", NX), ca.SX.sym("u", NU)
    step = discrete_step(xs, us, params.uav, 0.5, method)
    f = ca.Function("f", [xs, us], [step, ca.jacobian(step, ca.vertcat(xs, us))])
    val, jac = f(X, U)
    np.testing.assert_allclose(np.asarray(val).ravel(), discrete_step(X, U, params.uav, 0.5, method), rtol=1e-12, atol=1e-12)
    z = np.concatenate([X, U])
    fd = np.zeros((NX, NX + NU))
    for i in range(NX + NU):
        e = np.zeros(NX + NU)
        e[i] = 1e-6
        a, b = z + e, z - e
        fd[:, i] = (discrete_step(a[:NX], a[NX:], params.uav, 0.5, method) - discrete_step(b[:NX], b[NX:], params.uav, 0.5, method)) / 2e-6
    np.testing.assert_allclose(np.asarray(jac), fd, rtol=1e-5, atol=1e-6)


def test_integrator_accuracy_over_one_period(params) -> None:
    ref = _fine(X, U, params.uav, 0.5)
    err = {m: np.abs(discrete_step(X, U, params.uav, 0.5, m) - ref).max() for m in INTEGRATORS}
    assert err["lag_simpson"] < 0.01 < err["euler"]
    assert err["rk4"] < err["euler"]


def test_euler_is_eq11(params) -> None:
    np.testing.assert_allclose(discrete_step(X, U, params.uav, 0.5, "euler"), X + 0.5 * xdot(X, U, params.uav))


def test_unknown_integrator_is_rejected(params) -> None:
    with pytest.raises(ValueError, match="integrator"):
        discrete_step(X, U, params.uav, 0.5, "midpoint")


def test_rollout_and_conversions(params) -> None:
    us = np.tile(U, (4, 1))
    xs = rollout(X, us, params.uav, 0.5, "rk4")
    assert xs.shape == (5, NX)
    np.testing.assert_allclose(xs[1], discrete_step(X, U, params.uav, 0.5, "rk4"))
    s = vehicle_state(X, 3.0)
    assert isinstance(s, VehicleState) and s.stamp_s == 3.0
    np.testing.assert_allclose(state_vector(s), X)


def test_clamp_controls(params) -> None:
    u = clamp_controls(np.array([100.0, -5.0, 1.0]), params.uav)
    assert u.tolist() == [params.uav.v0_m_s + params.uav.v_max_m_s, -params.uav.w_chi_max_rad_s, params.uav.w_gamma_max_rad_s]
