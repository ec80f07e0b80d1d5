"""The paper's NMPC (Section IV, Eqs. 12-23, 38, 39) for one relay UAV of a pair.

Built once with CasADi (single shooting: the Euler model of Eq. 11 is unrolled symbolically,
so the decision vector is the N controls plus the soft constraints' slacks), solved every tick:

- cost Eqs. 12-17 with per-stage orbits (centre, height) and the pair UAV's predicted
  positions (the d~ term is switched off when there is no pair plan);
- control limits Eqs. 19-21 as hard bounds;
- UAV-UAV separation r_c (Eq. 22), circular no-fly zones (Eq. 23, with each zone's own
  radius) and the flight-path angle limit as soft constraints ``S_k <= s_k, s_k >= 0`` with
  an exact penalty ``mu_c (s_k + s_k^2 / 2)`` in the cost: the problem is always feasible,
  and with no violation available the slack is zero, so the constraint holds exactly.
  Separation and the no-fly zones have a slack each at each stage, the path angle one over
  the horizon (its largest excess): with one shared slack, a stage that paid to exceed
  gamma_max (a steep dive for a falling orbit) had its no-fly zones relaxed by as much for
  free, and the UAV flew into them; with one slack per group over the horizon, a zone
  entered at one stage was free at every other (held-out routes: -13.9 m), and with
  separation and zones sharing one per stage, zones were entered on 4 of 38 routes
  (docs/benchmarks.md). An NMPC built with ``max_no_fly = 0`` (the companion's without
  ``--no-fly``; with it, one slot per zone) has no zone slacks;
- warm start by shifting the last solution one step (Eq. 39), initial guess Eq. 38;
- optional wrong-way recovery (not in the paper; ``params.nmpc.q_circ`` > 0): a circulation
  term switched on while :attr:`Nmpc.circulation` (``companion.circulation``) says the UAV
  has been circling its orbit clockwise for ``wrong_way_s``;
- solver by measurement (docs/benchmarks.md): ``sqpmethod`` with the ``daqp`` QP solver and a
  Gauss-Newton Hessian, as generated C code where a compiler is available (the default,
  params.nmpc.solver = "sqpmethod"), or IPOPT; one stacked parameter vector per call.

A failed or late solve falls back, for that tick, to the last plan shifted, then to LVFG;
every case is counted in :attr:`Nmpc.counters`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from companion.circulation import (
    CirculationMonitor,
    centre_velocity,
    circulation_ratio,
    circulation_shortfall,
)
from companion.climb_preview import climb_preview
from companion.guidance import (
    FloatArray,
    GuidanceCounters,
    GuidanceError,
    GuidanceInput,
    GuidanceOutput,
    GuidanceStatus,
    NoFlyZone,
    Plan,
    check_input,
    command_from_plan,
    shifted,
)
from companion.lvfg import Lvfg
from companion.model import (
    ICHI,
    IGAMMA,
    INTEGRATORS,
    IUV,
    IUWCHI,
    IUWGAMMA,
    IV,
    IX,
    IY,
    IZ,
    NU,
    NX,
    discrete_step,
    rollout,
    state_vector,
)
from companion.params import Params

_EPS_D = 1e-6  # smoothing inside square roots (m^2, normalised units)

# QP solvers for sqpmethod and their quiet options (measured in docs/benchmarks.md)
QP_SOLVERS: dict[str, dict[str, Any]] = {
    "daqp": {},
    "qrqp": {"print_iter": False, "print_header": False, "print_info": False},
}


# "auto" compiles up to this horizon: the single-shooting code grows with N^2 and gcc takes
# a few seconds at N = 6, tens of seconds at N = 12 and many minutes at N = 20 on a busy box
CODEGEN_MAX_HORIZON = 12


def zone_entry_m(states: FloatArray, zones: tuple[NoFlyZone, ...]) -> float:
    """How deep the deepest planned stage is inside a zone (horizontal metres; <= 0: outside
    every zone at every stage)."""
    x, y = states[:, IX], states[:, IY]
    return max(float(np.max(z.radius_m - np.hypot(x - z.centre_x_m, y - z.centre_y_m)))
               for z in zones)


def jit_available() -> bool:
    """True if a C compiler is on PATH for generated solver code (the board may have none)."""
    from companion.nmpc_codegen import compiler

    return compiler() is not None


@dataclass(frozen=True, slots=True)
class _Layout:
    """Where each block sits in the stacked parameter vector."""

    n: int
    m: int  # no-fly zone slots

    @property
    def x0(self) -> slice:
        return slice(0, NX)

    @property
    def centre(self) -> slice:  # (N+1) x 2, row-major
        return slice(NX, NX + 2 * (self.n + 1))

    @property
    def height(self) -> slice:
        a = NX + 2 * (self.n + 1)
        return slice(a, a + self.n + 1)

    @property
    def pair(self) -> slice:  # (N+1) x 3
        a = NX + 3 * (self.n + 1)
        return slice(a, a + 3 * (self.n + 1))

    @property
    def scalars(self) -> slice:  # r_d, pair on/off, r_c
        a = NX + 6 * (self.n + 1)
        return slice(a, a + 3)

    @property
    def circ(self) -> slice:  # circulation term on/off, orbit-centre velocity (2)
        a = NX + 6 * (self.n + 1) + 3
        return slice(a, a + 3)

    @property
    def nfz(self) -> slice:  # m x (cx, cy, radius, on)
        a = NX + 6 * (self.n + 1) + 6
        return slice(a, a + 4 * self.m)

    @property
    def size(self) -> int:
        return NX + 6 * (self.n + 1) + 6 + 4 * self.m


class Nmpc:
    """One UAV's NMPC. ``step`` is the :class:`companion.guidance.Guidance` entry point.

    ``backend``: ``"auto"`` compiles the solver to C when a compiler is available and falls
    back to CasADi's interpreter otherwise (the reason is in :attr:`backend_note`);
    ``"codegen"`` insists (raises if it cannot); ``"interpreted"`` never compiles.
    """

    name = "nmpc"

    def __init__(
        self,
        params: Params,
        *,
        horizon: int | None = None,
        max_no_fly: int = 4,
        solver: str | None = None,
        qpsol: str = "daqp",
        max_iter: int | None = None,
        tol: float = 1e-6,
        integrator: str = "lag_simpson",
        hessian: str = "gauss-newton",
        terminal_turn: bool = True,
        zone_escape: bool = True,
        backend: str = "auto",
        cache_dir: Path | None = None,
        deadline_s: float | None = None,
        timer: Callable[[], float] = time.perf_counter,
    ) -> None:
        self._p = params
        self._zone_escape = zone_escape
        self._n = int(horizon if horizon is not None else params.nmpc.horizon)
        if not 1 <= self._n <= 200:
            raise ValueError(f"horizon must be in [1, 200], got {self._n}")
        if max_no_fly < 0:
            raise ValueError(f"max_no_fly must be >= 0, got {max_no_fly}")
        self._solver_name = solver or params.nmpc.solver
        if self._solver_name not in ("sqpmethod", "ipopt"):
            raise ValueError(f"solver must be 'sqpmethod' or 'ipopt', got {self._solver_name!r}")
        if qpsol not in QP_SOLVERS:
            raise ValueError(f"qpsol must be one of {', '.join(QP_SOLVERS)}, got {qpsol!r}")
        if integrator not in INTEGRATORS:
            raise ValueError(f"integrator must be one of {INTEGRATORS}, got {integrator!r}")
        if hessian not in ("gauss-newton", "exact"):
            raise ValueError(f"hessian must be 'gauss-newton' or 'exact', got {hessian!r}")
        self._hessian = hessian
        self._terminal_turn = bool(terminal_turn)  # False only to measure what it buys
        if backend not in ("auto", "codegen", "interpreted"):
            raise ValueError(f"backend must be 'auto', 'codegen' or 'interpreted', got {backend!r}")
        self._ts = params.nmpc.ts_s
        # climb preview (companion.climb_preview): metres a climb-limited UAV gains per stage
        self._climb_stage_m = params.nmpc.climb_preview_rate_m_s * self._ts
        self._preview = params.nmpc.climb_preview_s > 0
        self._m = max_no_fly
        self._stage_slacks = 2 if max_no_fly else 1  # separation (, no-fly zones) per stage
        self._n_slack = self._stage_slacks * self._n + 1  # + the path angle's
        self._qpsol = qpsol
        self._integrator = integrator
        self._max_iter = int(max_iter if max_iter is not None else params.nmpc.max_iter)
        self._deadline_s = deadline_s if deadline_s is not None else 0.8 * params.companion.tick_s
        self._timer = timer
        self._lay = _Layout(self._n, self._m)
        self._lvfg = Lvfg(params, horizon=self._n)
        self._kkt_tol = max(100.0 * tol, 1e-5)
        self._fn: ca.Function
        self._build(tol)
        self.backend = "interpreted"
        self.backend_note = "interpreted by request" if backend == "interpreted" else ""
        if backend != "interpreted":
            if self._solver_name != "sqpmethod":
                if backend == "codegen":
                    raise RuntimeError("code generation is only supported for sqpmethod")
                self.backend_note = "IPOPT is not code-generated: interpreted"
            elif backend == "auto" and self._n > CODEGEN_MAX_HORIZON:
                self.backend_note = (
                    f"N = {self._n} > {CODEGEN_MAX_HORIZON}: the generated code would take "
                    "minutes to compile; interpreted"
                )
            else:
                from companion.nmpc_codegen import CodegenError, compile_function, default_cache_dir

                try:
                    self._fn = compile_function(self._fn, cache_dir or default_cache_dir())
                    self.backend = "codegen"
                except CodegenError as exc:
                    if backend == "codegen":
                        raise
                    self.backend_note = f"code generation unavailable ({exc}): interpreted"
        self.counters = GuidanceCounters()
        self._last: Plan | None = None
        # whether the UAV flew _last (the loop may fly another law instead: not_flown); the
        # shifted-plan fallback only shifts a flown plan, the warm start any
        self._last_flown = False
        self._lam: FloatArray | None = None
        w = params.nmpc
        self.circulation = CirculationMonitor(w.wrong_way_s, w.wrong_way_ratio, 3.0 * self._ts)

    # ------------------------------------------------------------------ build
    @property
    def horizon(self) -> int:
        return self._n

    @property
    def ts_s(self) -> float:
        return self._ts

    @property
    def zone_slots(self) -> int:
        """How many no-fly zones a step may be given (``max_no_fly`` at the build)."""
        return self._m

    @property
    def solver_name(self) -> str:
        return f"{self._solver_name}+{self._qpsol}" if self._solver_name == "sqpmethod" else "ipopt"

    def _build(self, tol: float) -> None:
        p, n, m, lay = self._p, self._n, self._m, self._lay
        uav, w = p.uav, p.nmpc
        P = ca.SX.sym("p", lay.size)
        U = ca.SX.sym("u", NU, n)
        # slacks: per stage separation (and the no-fly zones, with zone slots), then the path
        # angle's over the horizon
        n_ss = self._stage_slacks
        S = ca.SX.sym("s", n_ss * n + 1)
        x = P[lay.x0]
        cen = ca.reshape(P[lay.centre], 2, n + 1)
        hgt = P[lay.height]
        pair = ca.reshape(P[lay.pair], 3, n + 1)
        r_d, pair_on, r_c = P[lay.scalars][0], P[lay.scalars][1], P[lay.scalars][2]
        circ_on, cvx, cvy = P[lay.circ][0], P[lay.circ][1], P[lay.circ][2]
        nfz = ca.reshape(P[lay.nfz], 4, m) if m else ca.SX(4, 0)
        rd2 = r_d * r_d
        w0 = uav.v0_m_s / r_d
        g: list[Any] = []
        res: list[Any] = []  # weighted residuals: cost = 1/2 |res|^2 + mu_c sum(s + s^2/2)
        gmax2 = uav.gamma_max_rad**2
        cos_sep = math.cos(p.mission.desired_separation_rad)
        xs: list[Any] = [x]
        for k in range(n + 1):
            rk = x[IX : IY + 1] - cen[:, k]
            rpk = pair[0:2, k] - cen[:, k]
            nr2 = ca.dot(rk, rk)
            rt = (rd2 - nr2) / rd2
            # Eq. (16), written for any desired separation Delta_d: |r||rp|(cos D - cos D_d),
            # which is r.rp + |r||rp| for the paper's Delta_d = pi
            dt = pair_on * (ca.dot(rk, rpk) - cos_sep * ca.sqrt(nr2 + _EPS_D) * ca.norm_2(rpk)) / rd2
            ht = (hgt[k] ** 2 - x[IZ] ** 2) / hgt[k] ** 2
            if k < n:
                u = U[:, k]
                res += [math.sqrt(w.q_r) * rt, math.sqrt(w.q_d) * dt, math.sqrt(w.q_h) * ht]
                res += [
                    math.sqrt(w.r_v) * (u[IUV] - uav.v0_m_s) / uav.v_max_m_s,
                    math.sqrt(w.r_wchi) * (u[IUWCHI] - w0) / uav.w_chi_max_rad_s,
                    math.sqrt(w.r_wgamma) * u[IUWGAMMA] / uav.w_gamma_max_rad_s,
                ]
            else:
                res += [math.sqrt(w.p_r) * rt, math.sqrt(w.p_d) * dt, math.sqrt(w.p_h) * ht]
            if k >= 1 and w.q_circ > 0:  # wrong-way recovery only (companion.circulation)
                a = circulation_ratio(x, cen[0, k], cen[1, k], cvx, cvy, r_d, uav.v0_m_s, ca)
                res.append(circ_on * math.sqrt(w.q_circ) * circulation_shortfall(a, ca))
            if k >= 1:
                s_sep, s_gam = S[n_ss * (k - 1)], S[n_ss * n]
                s_nfz = S[n_ss * (k - 1) + 1] if m else s_sep  # (unused without zone slots)
                d3 = x[IX : IZ + 1] - pair[:, k]
                sep = (r_c - ca.sqrt(ca.dot(d3, d3) + _EPS_D)) / r_c
                g.append(pair_on * sep - s_sep)
                for j in range(m):
                    dz = x[IX : IY + 1] - nfz[0:2, j]
                    rad = nfz[2, j]
                    g.append(nfz[3, j] * (rad - ca.sqrt(ca.dot(dz, dz) + _EPS_D)) / rad - s_nfz)
                g.append(x[IGAMMA] ** 2 / gmax2 - 1.0 - s_gam)
            if k < n:
                x = discrete_step(x, U[:, k], uav, self._ts, self._integrator)
                xs.append(x)
        # terminal safe turn (not in the paper): from the last stage the UAV can circle left at
        # full turn rate without entering a zone, so a zone met past the horizon can still be
        # turned away from. Without it the 3 s horizon let a UAV fly into a corner from which
        # no turn missed the zone (held-out routes with a zone, docs/guidance.md)
        r_turn = x[IV] / uav.w_chi_max_rad_s
        turn_c = x[IX : IY + 1] + r_turn * ca.vertcat(-ca.sin(x[ICHI]), ca.cos(x[ICHI]))
        for j in range(m if self._terminal_turn else 0):
            dz = turn_c - nfz[0:2, j]
            rad = nfz[2, j]
            g.append(nfz[3, j] * (rad + r_turn - ca.sqrt(ca.dot(dz, dz) + _EPS_D)) / rad
                     - S[n_ss * (n - 1) + 1])
        rvec = ca.vertcat(*res)
        cost = 0.5 * ca.dot(rvec, rvec) + w.mu_c * (ca.sum1(S) + 0.5 * ca.dot(S, S))
        wvec = ca.vertcat(ca.vec(U), S)
        gvec = ca.vertcat(*g)
        nw, ng = int(wvec.shape[0]), int(gvec.shape[0])
        self._nw, self._ng = nw, ng
        nlp = {"x": wvec, "p": P, "f": cost, "g": gvec}
        if self._solver_name == "sqpmethod":
            opts: dict[str, Any] = {
                "qpsol": self._qpsol,
                "qpsol_options": dict(QP_SOLVERS[self._qpsol], error_on_fail=False),
                "hessian_approximation": "exact",
                "max_iter": self._max_iter,
                "tol_pr": tol,
                "tol_du": tol,
                "print_header": False,
                "print_iteration": False,
                "print_status": False,
                "print_time": False,
                "error_on_fail": False,
            }
        else:
            opts = {
                "ipopt": {"print_level": 0, "max_iter": max(self._max_iter, 100), "tol": tol,
                          "constr_viol_tol": max(tol, 1e-12), "sb": "yes"},
                "print_time": False,
                "error_on_fail": False,
            }
        if self._solver_name == "sqpmethod" and self._hessian == "gauss-newton":
            # J^T J of the weighted residuals (+ the slack penalty's curvature): positive
            # semi-definite whatever the constraints do, so the QP stays convex
            lam_f, lam_g = ca.SX.sym("lam_f"), ca.SX.sym("lam_g", ng)
            jr = ca.jacobian(rvec, wvec)
            hdiag = ca.DM(np.concatenate([np.zeros(NU * n), np.full(self._n_slack, w.mu_c)]))
            hgn = lam_f * (ca.mtimes(jr.T, jr) + ca.diag(hdiag))
            opts["hess_lag"] = ca.Function(
                "nmpc_hess_gn", [wvec, P, lam_f, lam_g], [hgn],
                ["x", "p", "lam_f", "lam_g"], ["hess_gamma_x_x"],
            )
        solver = ca.nlpsol("nmpc_nlp", self._solver_name, nlp, opts)
        lo = np.tile([uav.v0_m_s - uav.v_max_m_s, -uav.w_chi_max_rad_s, -uav.w_gamma_max_rad_s], n)
        hi = np.tile([uav.v0_m_s + uav.v_max_m_s, uav.w_chi_max_rad_s, uav.w_gamma_max_rad_s], n)
        lbx = np.concatenate([lo, np.zeros(self._n_slack)])
        ubx = np.concatenate([hi, np.full(self._n_slack, np.inf)])
        self._u_lo, self._u_hi = lo.reshape(n, NU), hi.reshape(n, NU)
        # one stacked input z = (w0, p, lam_x0, lam_g0), one stacked output
        # y = (w, f, lam_x, lam_g, kkt, viol): a single conversion each way per tick
        npar = lay.size
        z = ca.MX.sym("z", nw + npar + nw + ng)
        w0s, ps, lxs, lgs = ca.vertsplit(z, [0, nw, nw + npar, nw + npar + nw, nw + npar + nw + ng])
        r = solver(x0=w0s, p=ps, lbx=lbx, ubx=ubx, lbg=-np.inf, ubg=0.0, lam_x0=lxs, lam_g0=lgs)
        # solver-independent status: KKT stationarity and primal violation at the result
        ws, ps2 = ca.SX.sym("w", nw), ca.SX.sym("p", npar)
        fs, gs = ca.substitute([cost, gvec], [wvec, P], [ws, ps2])
        lgx, lxx = ca.SX.sym("lg", ng), ca.SX.sym("lx", nw)
        stat = ca.gradient(fs, ws) + ca.jtimes(gs, ws, lgx, True) + lxx
        viol = ca.mmax(ca.vertcat(gs, lbx - ws, ws - np.where(np.isinf(ubx), 1e20, ubx), 0))
        kkt = ca.Function("nmpc_kkt", [ws, ps2, lgx, lxx], [ca.norm_inf(stat), viol, fs])
        k_out = kkt(r["x"], ps, r["lam_g"], r["lam_x"])
        roll = ca.Function("nmpc_roll", [wvec, P], [ca.vec(ca.horzcat(*xs))])
        xsol = roll(r["x"], ps)
        y = ca.vertcat(r["x"], r["f"], r["lam_x"], r["lam_g"], xsol, k_out[0], k_out[1])
        self._fn = ca.Function("nmpc_step", [z], [y])
        self._solver = solver
        self._f_fn = ca.Function("nmpc_f", [wvec, P], [cost])
        self._g_fn = ca.Function("nmpc_g", [wvec, P], [gvec])
        self._zbuf = np.zeros(nw + npar + nw + ng)

    # ------------------------------------------------------------------ tick
    def not_flown(self) -> None:
        """The loop flew another law than this step's plan (e.g. a suboptimal iterate it
        refused): the plan still warm-starts the next solve, but a failed solve falls back to
        LVFG, not to shifting a plan the UAV never followed."""
        self._last_flown = False

    def reset(self) -> None:
        self.counters = GuidanceCounters()
        self._last = None
        self._last_flown = False
        self._lam = None
        self._lvfg.reset()
        self.circulation.reset()

    def initial_guess(self, radius_m: float) -> FloatArray:
        """Eq. (38): u = (v0, v0 / r_d, 0) at every stage."""
        u = self._p.uav
        return np.tile([u.v0_m_s, u.v0_m_s / radius_m, 0.0], (self._n, 1))

    def pack(self, inp: GuidanceInput, x0: FloatArray, cen: FloatArray, hgt: FloatArray) -> FloatArray:
        """The stacked parameter vector for one solve (exposed for the benchmark)."""
        lay, n = self._lay, self._n
        pv = np.empty(lay.size)
        pv[lay.x0] = x0
        pv[lay.centre] = cen.reshape(-1)
        pv[lay.height] = hgt
        if inp.pair is not None:
            times = inp.state.stamp_s + self._ts * np.arange(n + 1)
            pv[lay.pair] = inp.pair.positions_at(times).reshape(-1)
            on = 1.0
        else:
            pv[lay.pair] = np.repeat(x0[None, IX : IZ + 1] + 1e4, n + 1, axis=0).reshape(-1)
            on = 0.0
        pv[lay.scalars] = (inp.radius_m, on, self._p.nmpc.r_c_m)
        if self._p.nmpc.q_circ > 0:  # the wrong-way recovery's switch and centre velocity
            vc = centre_velocity(cen, self._ts)
            pv[lay.circ] = (1.0 if self.circulation.active else 0.0, vc[0], vc[1])
        else:
            pv[lay.circ] = 0.0
        z = np.zeros((self._m, 4))
        z[:, 2] = 1.0
        # zones are kept at the sampling instants only: inflate each so that the path between
        # two samples outside it misses the zone: the straight chord (at most (v0 + v_max) Ts
        # long) plus the sagitta of a full-rate turn's arc over it, w_max v Ts^2 / 8
        uav = self._p.uav
        v_top = uav.v0_m_s + uav.v_max_m_s
        half = 0.5 * v_top * self._ts
        sag = uav.w_chi_max_rad_s * v_top * self._ts**2 / 8.0
        for i, nf in enumerate(inp.no_fly):
            z[i] = (nf.centre_x_m, nf.centre_y_m, math.hypot(nf.radius_m, half) + sag, 1.0)
        pv[lay.nfz] = z.reshape(-1)
        return pv

    def step(self, inp: GuidanceInput, guess: FloatArray | None = None) -> GuidanceOutput:
        """One tick. ``guess`` (N, 3) replaces the warm start (Eq. 39) for this solve only
        (benchmarks, cross-checks)."""
        t0 = self._timer()
        c = self.counters
        c.ticks += 1
        cen, hgt, filled = check_input(inp, self._n)
        if len(inp.no_fly) > self._m:
            raise GuidanceError(
                f"{len(inp.no_fly)} no-fly zones but this NMPC was built for {self._m} "
                "(raise max_no_fly)"
            )
        c.orbit_filled += filled
        if self._preview and inp.ahead is not None:
            try:
                hgt = climb_preview(hgt, inp.ahead.height_m, inp.ahead.valid,
                                    self._climb_stage_m)
            except ValueError as exc:  # a malformed ahead lookup: say so, command nothing
                raise GuidanceError(f"orbits ahead: {exc}") from None
        x0 = state_vector(inp.state)
        if not np.all(np.isfinite(hgt)):
            self.circulation.reset()
            return self._fallback(inp, x0, t0, "no valid orbit at any stage")
        self._watch_circulation(inp, x0, cen)
        nw, ng, npar = self._nw, self._ng, self._lay.size
        z = self._zbuf
        if guess is not None:
            g_arr = np.asarray(guess, dtype=float)
            if g_arr.shape != (self._n, NU) or not np.all(np.isfinite(g_arr)):
                raise GuidanceError(f"guess must be finite ({self._n}, {NU}), got {g_arr.shape}")
            z[: NU * self._n] = np.clip(g_arr, self._u_lo, self._u_hi).reshape(-1)
        else:
            z[: NU * self._n] = self._warm_start(inp).reshape(-1)
        z[NU * self._n : nw] = 0.0
        z[nw : nw + npar] = self.pack(inp, x0, cen, hgt)
        if self._lam is not None:
            z[nw + npar :] = self._lam
        else:
            z[nw + npar :] = 0.0
        try:
            y = np.array(self._fn.call([z])[0].nonzeros())
        except RuntimeError as exc:  # a QP/evaluation failure inside the solver
            c.failed += 1
            self._lam = None
            return self._fallback(inp, x0, t0, f"solver error: {str(exc).splitlines()[-1][:120]}")
        elapsed = self._timer() - t0
        wsol, cost = y[:nw], float(y[nw])
        kkt, viol = float(y[-2]), float(y[-1])
        repaired = False
        if np.all(np.isfinite(y)) and viol > 1e-4:
            # the SQP stopped with its slacks out of step with its controls (seen with a
            # zone active): judged by the true cost (slacks recomputed, so a zone entered is
            # paid for in full), the iterate may still beat the shifted last plan
            pv = z[nw : nw + npar]
            u_it = np.clip(wsol[: NU * self._n].reshape(self._n, NU), self._u_lo, self._u_hi)
            u_sh = self._shifted_last(inp)
            cost = self._true_cost(u_it, pv)
            repaired = u_sh is None or cost <= self._true_cost(u_sh, pv)
        if not np.all(np.isfinite(y)) or (viol > 1e-4 and not repaired):
            c.failed += 1
            self._lam = None
            return self._fallback(
                inp, x0, t0, f"solver failed (kkt {kkt:.2g}, violation {viol:.2g})"
            )
        if elapsed > self._deadline_s:
            c.late += 1
            return self._fallback(inp, x0, t0, f"late solve ({elapsed * 1e3:.1f} ms)")
        controls = np.clip(wsol[: NU * self._n].reshape(self._n, NU), self._u_lo, self._u_hi)
        a = nw + 1 + nw + ng
        states = y[a : a + NX * (self._n + 1)].reshape(self._n + 1, NX)
        escaped = False
        if (self._zone_escape and inp.no_fly and guess is None
                and elapsed < 0.5 * self._deadline_s  # (room for a second solve)
                and zone_entry_m(states, inp.no_fly) > 0.0):
            alt = self._escape(z, controls)
            if alt is not None:
                y, cost, kkt = alt
                repaired, escaped = False, True
                controls = np.clip(y[: NU * self._n].reshape(self._n, NU), self._u_lo,
                                   self._u_hi)
                states = y[a : a + NX * (self._n + 1)].reshape(self._n + 1, NX)
        self._lam = None if repaired else y[nw + 1 : nw + 1 + nw + ng].copy()
        plan = Plan(stamp_s=inp.state.stamp_s, ts_s=self._ts, states=states, controls=controls)
        self._last, self._last_flown = plan, True
        converged = kkt <= self._kkt_tol * (1.0 + abs(cost)) and not repaired
        status = GuidanceStatus.OK if converged else GuidanceStatus.SUBOPTIMAL
        if converged:
            c.ok += 1
        else:
            c.suboptimal += 1
        solve_s = self._timer() - t0
        c.solve_time_s.append(solve_s)
        return GuidanceOutput(
            plan=plan,
            command=command_from_plan(states, controls),
            status=status,
            solve_time_s=solve_s,
            iterations=-1,
            cost=cost,
            detail=f"kkt {kkt:.2g}" + (f"; violation {viol:.2g}, slacks recomputed: beats the "
                                       "shifted plan" if repaired else "")
            + ("; wrong-way recovery" if self.circulation.active else "")
            + ("; zone escape: turned the other way" if escaped else ""),
        )

    def _escape(self, z: FloatArray,
                controls: FloatArray) -> tuple[FloatArray, float, float] | None:
        """The plan enters a no-fly zone: the zone constraint is not convex, and the warm
        start keeps turning the way the last plan turned, so solve once more from the
        opposite full-rate turn at v0 (cold multipliers). Returns (solver output, cost, kkt)
        when that plan is better by the true cost (slacks recomputed), else None."""
        nw, npar = self._nw, self._lay.size
        pv = z[nw : nw + npar]
        self.counters.zone_escape_tries += 1
        turn = float(np.sum(controls[:, IUWCHI]))
        alt_u = np.empty_like(controls)
        alt_u[:, IUV] = self._p.uav.v0_m_s
        alt_u[:, IUWCHI] = -math.copysign(self._p.uav.w_chi_max_rad_s, turn)
        alt_u[:, IUWGAMMA] = 0.0
        z2 = z.copy()
        z2[: NU * self._n] = np.clip(alt_u, self._u_lo, self._u_hi).reshape(-1)
        z2[NU * self._n : nw] = 0.0
        z2[nw + npar :] = 0.0
        try:
            y2 = np.array(self._fn.call([z2])[0].nonzeros())
        except RuntimeError:
            return None
        if not np.all(np.isfinite(y2)) or float(y2[-1]) > 1e-4:
            return None
        u2 = np.clip(y2[: NU * self._n].reshape(self._n, NU), self._u_lo, self._u_hi)
        if self._true_cost(u2, pv) >= self._true_cost(controls, pv):
            return None
        self.counters.zone_escapes += 1
        return y2, float(y2[nw]), float(y2[-2])

    def cost_of(self, inp: GuidanceInput, controls: FloatArray) -> float:
        """The cost (Eq. 12 plus the soft-constraint penalties, slacks chosen optimally) of
        given controls for an input: lets a benchmark compare solvers on the same problem."""
        cen, hgt, _ = check_input(inp, self._n)
        return self._true_cost(controls, self.pack(inp, state_vector(inp.state), cen, hgt))

    def _true_cost(self, controls: FloatArray, pv: FloatArray) -> float:
        """Eq. 12 plus the penalties of controls (N, 3) for a packed parameter vector, every
        slack at the smallest value its constraints allow."""
        n, m = self._n, self._m
        w = np.concatenate([np.asarray(controls, dtype=float).reshape(-1),
                            np.zeros(self._n_slack)])
        g_all = np.asarray(self._g_fn(w, pv)).reshape(-1)
        g = g_all[: n * (m + 2)].reshape(n, -1)  # per stage: sep, m zones, gamma
        stage = [g[:, 0]] + ([g[:, 1 : 1 + m].max(axis=1)] if m else [])
        slack = np.stack(stage, axis=1)  # (n, stage slacks)
        if m and self._terminal_turn:  # then the terminal safe turn, one per zone, on the
            # last stage's no-fly slack
            slack[-1, 1] = max(slack[-1, 1], float(g_all[n * (m + 2) :].max()))
        w[NU * n : NU * n + slack.size] = np.maximum(slack, 0.0).reshape(-1)
        w[-1] = max(float(g[:, -1].max()), 0.0)  # the path angle's, over the horizon
        return float(self._f_fn(w, pv))

    # ------------------------------------------------------------------ helpers
    def _watch_circulation(self, inp: GuidanceInput, x0: FloatArray, cen: FloatArray) -> None:
        """Wrong-way recovery (companion.circulation): the circulation term is switched on
        while the monitor says so (and counted)."""
        if self._p.nmpc.q_circ <= 0:
            return
        vc = centre_velocity(cen, self._ts)
        a = float(circulation_ratio(x0, float(cen[0, 0]), float(cen[0, 1]), float(vc[0]),
                                    float(vc[1]), inp.radius_m, self._p.uav.v0_m_s))
        mon = self.circulation
        mon.update(inp.state.stamp_s, a)
        if mon.started:
            # the warm start is kept: the shifted plan already turns the way the SQP will
            # continue (measured: Eq. 38's counter-clockwise guess turns outside-orbit UAVs
            # outwards and costs 2-3 m of orbit distance, docs/results.md)
            self.counters.circulation_recoveries += 1
        if mon.active:
            self.counters.circulation_ticks += 1

    def _warm_start(self, inp: GuidanceInput) -> FloatArray:
        """Eq. (39) from the last own plan, else Eq. (38)."""
        u = self._shifted_last(inp)
        return u if u is not None else self.initial_guess(inp.radius_m)

    def _steps_since_last(self, inp: GuidanceInput) -> int | None:
        """Whole ticks since the last own plan, or None without one."""
        last = self._last
        return None if last is None else int(round((inp.state.stamp_s - last.stamp_s) / self._ts))

    def _shifted_last(self, inp: GuidanceInput) -> FloatArray | None:
        """The last own plan's controls shifted to now (Eq. 39), or None."""
        steps = self._steps_since_last(inp)
        if self._last is None or steps is None or steps < 1:
            return None
        return shifted(self._last.controls, steps)

    def _fallback(self, inp: GuidanceInput, x0: FloatArray, t0: float, why: str) -> GuidanceOutput:
        c = self.counters
        u = self._shifted_last(inp) if self._last_flown else None
        if u is not None:
            steps = self._steps_since_last(inp)
            c.fallback_shift += 1
            states = rollout(x0, u, self._p.uav, self._ts, self._integrator)
            plan = Plan(stamp_s=inp.state.stamp_s, ts_s=self._ts, states=states, controls=u)
            dt = self._timer() - t0
            c.solve_time_s.append(dt)
            return GuidanceOutput(
                plan=plan,
                command=command_from_plan(states, u),
                status=GuidanceStatus.FALLBACK_SHIFT,
                solve_time_s=dt,
                detail=f"{why}; last plan shifted {steps} step(s)",
            )
        out = self._lvfg.step(inp)
        dt = self._timer() - t0
        c.solve_time_s.append(dt)
        if out.status is GuidanceStatus.NO_ORBIT:
            c.no_orbit += 1
            status = GuidanceStatus.NO_ORBIT
        else:
            c.fallback_lvfg += 1
            status = GuidanceStatus.FALLBACK_LVFG
        self._last, self._last_flown = None, False  # an LVFG plan is not shifted as the NMPC's own
        return GuidanceOutput(
            plan=out.plan,
            command=out.command,
            status=status,
            solve_time_s=dt,
            detail=f"{why}; {out.detail}" if out.detail else f"{why}; LVFG",
        )
