"""NMPC solve time per UAV per tick, called from Python, over a 300-tick closed loop.

Two UAVs fly the kinematic backend (RK4, 50 Hz) after a convoy driving at 6 m/s whose orbit
jumps 15 m in height twice (synthetic orbits, so the figure does not depend on the map or
table code). Per horizon N = 6, 12, 20, 40: median and p99 of the guidance step time (stacked
parameter vector in, plan out, everything the companion pays), and the cost each fast
solve reached against a tightly converged IPOPT solve (tol 1e-10, warm-started at the fast
solution and cold from Eq. 38, the lower of the two) of the same problem, so a solver that
is fast but wrong shows up as a cost gap. At N = 6 the candidate solvers are compared too
(the measurement behind the default).

``python -m sim.bench nmpc [--quick]``
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from companion.guidance import GuidanceInput, GuidanceOutput, NoFlyZone
from companion.nmpc import Nmpc
from companion.params import Params, load_default_params
from sim.kinematic import SyntheticOrbitSource, initial_states, run_closed_loop, straight_route


class _Recorder:
    """Wraps an Nmpc and keeps every input and output (for the IPOPT cross-check)."""

    def __init__(self, inner: Nmpc) -> None:
        self.inner = inner
        self.name = inner.name
        self.inputs: list[GuidanceInput] = []
        self.outputs: list[GuidanceOutput] = []
        self.wall_s: list[float] = []

    @property
    def horizon(self) -> int:
        return self.inner.horizon

    @property
    def ts_s(self) -> float:
        return self.inner.ts_s

    @property
    def counters(self) -> Any:
        return self.inner.counters

    def reset(self) -> None:
        self.inner.reset()

    def not_flown(self) -> None:
        self.inner.not_flown()

    def step(self, inp: GuidanceInput) -> GuidanceOutput:
        t0 = time.perf_counter()
        out = self.inner.step(inp)
        self.wall_s.append(time.perf_counter() - t0)
        self.inputs.append(inp)
        self.outputs.append(out)
        return out


# the companion's build (relay-companion run, preflight) without --no-fly: no zone slots
ONBOARD: dict[str, Any] = {"max_no_fly": 0}
# with --no-fly, one slot per zone: one 15 m zone on the orbit 40 % into the loop
ZONE_ON_ORBIT = "zone on orbit"


def _zone_on_orbit(params: Params, dur_s: float) -> tuple[NoFlyZone, ...]:
    t = 0.4 * dur_s
    cx = 6.0 * t * math.cos(0.4) + 12.0
    cy = 6.0 * t * math.sin(0.4) - 6.0
    return (NoFlyZone(cx, cy + params.orbit.r_d_m, 15.0),)


def _loop(params: Params, ticks: int, **kw: Any) -> tuple[list[_Recorder], float]:
    ts = params.nmpc.ts_s
    dur = (ticks - 1) * ts
    route = straight_route(6.0, dur, heading_rad=0.4)
    src = SyntheticOrbitSource(60.0, offset_xy_m=(12.0, -6.0), height_step_m=15.0,
                               step_x_m=0.3 * 6.0 * dur)
    x0 = initial_states(np.array([0.0, 0.0]), 50.0, 55.0, 18.0, (0.3, 2.6))
    # the NMPC's own solve_time_s is thread CPU time (what the solver costs, free of the
    # preemption of a shared box); the recorder keeps the wall time around the call too
    zones = _zone_on_orbit(params, dur) if kw.pop(ZONE_ON_ORBIT, False) else ()
    recs = [_Recorder(Nmpc(params, timer=time.thread_time, **kw)) for _ in range(2)]
    t0 = time.perf_counter()
    run_closed_loop(recs, route, src, params, duration_s=dur, x0=x0, no_fly=zones)
    return recs, time.perf_counter() - t0


def _gaps(params: Params, rec: _Recorder, n: int, every: int) -> list[float]:
    ref = Nmpc(params, horizon=n, solver="ipopt", tol=1e-10, backend="interpreted", **ONBOARD)
    gaps = []
    for inp, out in list(zip(rec.inputs, rec.outputs))[::every]:
        if out.status.value not in ("ok", "suboptimal"):
            continue
        fast = rec.inner.cost_of(inp, out.plan.controls)
        best = np.inf
        for warm in (out.plan.controls, None):
            ref.reset()
            r = ref.step(inp, guess=warm)
            if r.status.value in ("ok", "suboptimal"):
                best = min(best, ref.cost_of(inp, r.plan.controls))
        if np.isfinite(best):
            gaps.append((fast - best) / max(abs(best), 1e-9))
    return gaps


def _stats(recs: list[_Recorder]) -> dict[str, Any]:
    """Statistics over every tick but the first (the cold start from Eq. 38, kept apart)."""
    cpu = np.array([o.solve_time_s for r in recs for o in r.outputs[1:]]) * 1e3
    wall = np.array([w for r in recs for w in r.wall_s[1:]]) * 1e3
    first = [r.wall_s[0] * 1e3 for r in recs]
    kinds: dict[str, int] = {}
    for r in recs:
        for o in r.outputs:
            kinds[o.status.value] = kinds.get(o.status.value, 0) + 1
    return {"median_ms": float(np.median(cpu)), "p99_ms": float(np.percentile(cpu, 99)),
            "max_ms": float(cpu.max()), "wall_median_ms": float(np.median(wall)),
            "wall_p99_ms": float(np.percentile(wall, 99)), "first_tick_wall_ms": first,
            "n": int(cpu.size), "status": kinds,
            "zone_escape_tries": sum(r.inner.counters.zone_escape_tries for r in recs),
            "zone_escapes": sum(r.inner.counters.zone_escapes for r in recs)}


def run(quick: bool) -> dict[str, Any]:
    params = load_default_params()
    ticks = 60 if quick else 300
    horizons = (6, 12) if quick else (6, 12, 20, 40)
    out: dict[str, Any] = {"ticks": ticks, "horizons": {}, "solvers_n6": {}}
    table: list[list[Any]] = []
    for n in horizons:
        build0 = time.perf_counter()
        probe = Nmpc(params, horizon=n, **ONBOARD)
        build_s = time.perf_counter() - build0
        recs, wall = _loop(params, ticks, horizon=n, **ONBOARD)
        s = _stats(recs)
        gaps = _gaps(params, recs[0], n, every=10 if n <= 12 else 30)
        s.update(backend=probe.backend, backend_note=probe.backend_note, build_s=build_s,
                 loop_wall_s=wall, cost_gap_median=float(np.median(gaps)) if gaps else None,
                 cost_gap_max=float(np.max(gaps)) if gaps else None, cost_checks=len(gaps))
        out["horizons"][n] = s
        table += [[f"N={n} solve CPU median / p99 ({probe.backend})",
                   f"{s['median_ms']:.3f} / {s['p99_ms']:.3f}", "ms"],
                  [f"N={n} solve wall median / p99", f"{s['wall_median_ms']:.3f} / {s['wall_p99_ms']:.3f}", "ms"],
                  [f"N={n} cost gap vs IPOPT 1e-10, max over {len(gaps)}",
                   f"{s['cost_gap_max']:.1e}" if gaps else "-", "rel"]]
        print(f"   N={n}: CPU median {s['median_ms']:.3f} ms, p99 {s['p99_ms']:.3f} ms, wall "
              f"{s['wall_median_ms']:.3f} / {s['wall_p99_ms']:.3f} ms, "
              f"gap max {s['cost_gap_max']}, {s['status']}", flush=True)
    # the measurement behind the default solver (N = 6, shorter loop)
    cand: dict[str, dict[str, Any]] = {
        "sqpmethod+daqp, Gauss-Newton, C code (default)": {},
        "the same with 4 no-fly zone slots (the kinematic cases' build), none set": {
            "max_no_fly": 4},
        "the same with 1 zone slot and a 15 m zone on the orbit (--no-fly, zone escape on)": {
            "max_no_fly": 1, ZONE_ON_ORBIT: True},
        "the same with 8 zone slots (--gcs-no-fly) and the 15 m zone on the orbit": {
            "max_no_fly": 8, ZONE_ON_ORBIT: True},
        "sqpmethod+daqp, Gauss-Newton, interpreted": {"backend": "interpreted"},
        "sqpmethod+qrqp, Gauss-Newton, interpreted": {"backend": "interpreted", "qpsol": "qrqp"},
        "sqpmethod+daqp, exact Hessian, interpreted": {"backend": "interpreted", "hessian": "exact"},
        "ipopt (exact Hessian), interpreted": {"backend": "interpreted", "solver": "ipopt"},
    }
    for label, kw in cand.items():
        recs, _ = _loop(params, 40 if quick else 120, **{**ONBOARD, **kw})
        s = _stats(recs)
        out["solvers_n6"][label] = s
        table.append([f"N=6 {label}: CPU median / p99", f"{s['median_ms']:.3f} / {s['p99_ms']:.3f}", "ms"])
        print(f"   {label}: {s['median_ms']:.3f} / {s['p99_ms']:.3f} ms, {s['status']}", flush=True)
    out["table"] = table
    return out
