"""The paper's 3-D UAV model (Eq. 10) and its Euler discretisation (Eq. 11), written once.

State ``x = (x, y, z, chi, gamma, v, w_chi, w_gamma)`` (ENU metres, course from east CCW,
flight-path angle, speed, course rate, path-angle rate); control ``u = (u_v, u_wchi,
u_wgamma)`` (commanded speed, turn rate, path-angle rate). The same function body serves
numpy arrays (shape (8,), floats) and CasADi symbols (SX/MX column vectors): the backend is
chosen from the argument type, so the NMPC's prediction and the simulator's integrator can
never drift apart.
"""

from __future__ import annotations

import math
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from companion.datatypes import VehicleState
from companion.frames import wrap_pi_scalar
from companion.params import UavParams

NX = 8
NU = 3
IX, IY, IZ, ICHI, IGAMMA, IV, IWCHI, IWGAMMA = range(NX)
IUV, IUWCHI, IUWGAMMA = range(NU)

FloatArray = NDArray[np.float64]


def _is_casadi(*args: Any) -> bool:
    return any(isinstance(a, ca.SX | ca.MX | ca.DM) for a in args)


def _np_stack(*e: Any) -> Any:
    return np.array(e, dtype=float)


def _backend(x: Any, u: Any) -> tuple[Any, Any, Any, Any, Any]:
    """(x, u, cos, sin, stack) for CasADi symbols or numpy arrays: the model is written once."""
    if _is_casadi(x, u):
        return x, u, ca.cos, ca.sin, ca.vertcat
    return np.asarray(x, dtype=float), np.asarray(u, dtype=float), np.cos, np.sin, _np_stack


def xdot(x: Any, u: Any, uav: UavParams) -> Any:
    """Eq. (10): the time derivative of the state. numpy in -> numpy (8,) out; CasADi in ->
    CasADi (8, 1) out."""
    x, u, cos, sin, stack = _backend(x, u)

    chi, gamma, v = x[ICHI], x[IGAMMA], x[IV]
    return stack(
        v * cos(chi) * cos(gamma),
        v * sin(chi) * cos(gamma),
        v * sin(gamma),
        x[IWCHI],
        x[IWGAMMA],
        (u[IUV] - v) / uav.tau_v_s,
        (u[IUWCHI] - x[IWCHI]) / uav.tau_wchi_s,
        (u[IUWGAMMA] - x[IWGAMMA]) / uav.tau_wgamma_s,
    )


def euler_step(x: Any, u: Any, uav: UavParams, ts_s: float) -> Any:
    """Eq. (11): ``x_{k+1} = x_k + Ts f(x_k, u_k)`` (numpy or CasADi)."""
    return x + ts_s * xdot(x, u, uav)


def rk4_step(x: Any, u: Any, uav: UavParams, dt_s: float) -> Any:
    """One classical Runge-Kutta step of Eq. (10) with ``u`` held (numpy or CasADi)."""
    k1 = xdot(x, u, uav)
    k2 = xdot(x + 0.5 * dt_s * k1, u, uav)
    k3 = xdot(x + 0.5 * dt_s * k2, u, uav)
    k4 = xdot(x + dt_s * k3, u, uav)
    return x + (dt_s / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def lag_simpson_step(x: Any, u: Any, uav: UavParams, ts_s: float) -> Any:
    """One period of Eq. (10) with ``u`` held, integrated semi-analytically: the three
    first-order lags (speed, course rate, path-angle rate) and their integrals (course,
    path angle) exactly, the position by Simpson's rule on the exact v, chi, gamma at 0,
    Ts/2 and Ts. Cheaper than RK4 and more accurate for Ts/tau = 1.5 (numpy or CasADi)."""
    x, u, cos, sin, stack = _backend(x, u)

    def lag(y0: Any, target: Any, tau: float, t: float) -> tuple[Any, Any]:
        """(y(t), integral of y over [0, t]) for y' = (target - y)/tau."""
        e = math.exp(-t / tau)
        return target + (y0 - target) * e, target * t + (y0 - target) * tau * (1.0 - e)

    def at(t: float) -> tuple[Any, Any, Any, Any, Any]:
        v, _ = lag(x[IV], u[IUV], uav.tau_v_s, t)
        wc, ic = lag(x[IWCHI], u[IUWCHI], uav.tau_wchi_s, t)
        wg, ig = lag(x[IWGAMMA], u[IUWGAMMA], uav.tau_wgamma_s, t)
        return v, x[ICHI] + ic, x[IGAMMA] + ig, wc, wg

    h = ts_s
    pts = [at(0.0), at(0.5 * h), at(h)]
    vel = [(v * cos(c) * cos(g), v * sin(c) * cos(g), v * sin(g)) for v, c, g, _, _ in pts]
    d = [h / 6.0 * (vel[0][i] + 4.0 * vel[1][i] + vel[2][i]) for i in range(3)]
    v1, c1, g1, wc1, wg1 = pts[2]
    return stack(x[IX] + d[0], x[IY] + d[1], x[IZ] + d[2], c1, g1, v1, wc1, wg1)


INTEGRATORS = ("euler", "rk4", "lag_simpson")


def discrete_step(x: Any, u: Any, uav: UavParams, ts_s: float, method: str = "euler") -> Any:
    """One sampling period: ``"euler"`` is the paper's Eq. (11); ``"rk4"`` one RK4 step of
    Eq. (10) (what the NMPC predicts with by default: Euler at Ts = 0.5 s spirals a circle
    outwards by ~2 % per step and over-shoots the 1/3 s lags, see docs/guidance.md)."""
    if method == "euler":
        return euler_step(x, u, uav, ts_s)
    if method == "rk4":
        return rk4_step(x, u, uav, ts_s)
    if method == "lag_simpson":
        return lag_simpson_step(x, u, uav, ts_s)
    raise ValueError(f"integrator must be one of {INTEGRATORS}, got {method!r}")


def rollout(
    x0: FloatArray, controls: FloatArray, uav: UavParams, ts_s: float, method: str = "euler"
) -> FloatArray:
    """Predicted states (N+1, 8) for controls (N, 3) from ``x0``: the NMPC's prediction."""
    n = controls.shape[0]
    xs = np.empty((n + 1, NX))
    xs[0] = x0
    for k in range(n):
        xs[k + 1] = discrete_step(xs[k], controls[k], uav, ts_s, method)
    return xs


def clamp_controls(u: FloatArray, uav: UavParams) -> FloatArray:
    """Project controls (..., 3) onto the Table I box |u_v - v0| <= v_max, |u_w| <= w_max."""
    out = np.array(u, dtype=float, copy=True)
    out[..., IUV] = np.clip(out[..., IUV], uav.v0_m_s - uav.v_max_m_s, uav.v0_m_s + uav.v_max_m_s)
    out[..., IUWCHI] = np.clip(out[..., IUWCHI], -uav.w_chi_max_rad_s, uav.w_chi_max_rad_s)
    out[..., IUWGAMMA] = np.clip(out[..., IUWGAMMA], -uav.w_gamma_max_rad_s, uav.w_gamma_max_rad_s)
    return out


def state_vector(s: VehicleState) -> FloatArray:
    """A :class:`VehicleState` as the model's state vector (8,)."""
    return np.array(
        [
            s.x_m,
            s.y_m,
            s.z_m,
            s.chi_rad,
            s.gamma_rad,
            s.airspeed_m_s,
            s.turn_rate_rad_s,
            s.path_angle_rate_rad_s,
        ],
        dtype=float,
    )


def vehicle_state(x: FloatArray, stamp_s: float) -> VehicleState:
    """The model's state vector (8,) as a :class:`VehicleState` (course wrapped to [-pi, pi))."""
    chi = wrap_pi_scalar(float(x[ICHI]))
    return VehicleState(
        stamp_s=stamp_s,
        x_m=float(x[IX]),
        y_m=float(x[IY]),
        z_m=float(x[IZ]),
        chi_rad=chi,
        gamma_rad=float(x[IGAMMA]),
        airspeed_m_s=float(x[IV]),
        turn_rate_rad_s=float(x[IWCHI]),
        path_angle_rate_rad_s=float(x[IWGAMMA]),
        ground_speed_m_s=float(x[IV] * np.cos(x[IGAMMA])),
    )
