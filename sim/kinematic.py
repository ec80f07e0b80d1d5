"""The fast kinematic backend: two relay UAVs on Eq. (10), RK4 at 50 Hz, guidance at 2 Hz.

Each tick (``params.nmpc.ts_s``) the convoy's positions at the horizon stages are read from
its (known) route, the orbit source gives one desired orbit per stage, and each UAV's
guidance is stepped with the pair UAV's plan from the previous tick (as over the radio: both
solve at the same time, each with what the other last published). The first command of each
plan is then held for the tick while Eq. (10) is integrated with RK4 at ``dt_s``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, fields

import numpy as np
from numpy.typing import NDArray

from companion.climb_preview import preview_stages, split_stages
from companion.datatypes import OrbitLookup, OrbitSource
from companion.guidance import Guidance, GuidanceInput, NoFlyZone, PairPlan
from companion.model import IX, IZ, NX, rk4_step, vehicle_state
from companion.params import Params

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class ConvoyRoute:
    """A timed convoy path: ``t_s`` (K,) increasing from 0, ``xy_m`` (K, 2) street level."""

    t_s: FloatArray
    xy_m: FloatArray
    name: str = ""

    def __post_init__(self) -> None:
        t = np.asarray(self.t_s, dtype=float)
        xy = np.asarray(self.xy_m, dtype=float)
        if t.ndim != 1 or t.size < 2 or xy.shape != (t.size, 2):
            raise ValueError(f"route needs t_s (K,) and xy_m (K, 2) with K >= 2, got {t.shape}, {xy.shape}")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(xy))) or np.any(np.diff(t) <= 0):
            raise ValueError("route times must be finite and strictly increasing, positions finite")
        object.__setattr__(self, "t_s", t)
        object.__setattr__(self, "xy_m", xy)

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1] - self.t_s[0])

    def at(self, times_s: FloatArray) -> FloatArray:
        """Positions (M, 2) at the given times (held at the ends)."""
        tt = np.asarray(times_s, dtype=float)
        return np.stack([np.interp(tt, self.t_s, self.xy_m[:, j]) for j in range(2)], axis=1)


class CachedOrbitSource:
    """An OrbitSource with a per-position cache (exact orbits are slow; the route's stage
    positions recur tick after tick). Keys are positions rounded to ``resolution_m``."""

    def __init__(self, source: OrbitSource, resolution_m: float = 1e-3) -> None:
        self._src = source
        self._res = resolution_m
        self._cache: dict[tuple[int, int], tuple[float, float, float, float, bool]] = {}
        self.hits = 0
        self.misses = 0

    def lookup(self, xy_m: FloatArray) -> OrbitLookup:
        xy = np.asarray(xy_m, dtype=float).reshape(-1, 2)
        keys = [(round(x / self._res), round(y / self._res)) for x, y in xy]
        miss = [i for i, k in enumerate(keys) if k not in self._cache]
        uniq: dict[tuple[int, int], int] = {}
        for i in miss:
            uniq.setdefault(keys[i], i)
        if uniq:
            idx = list(uniq.values())
            res = self._src.lookup(xy[idx])
            for j, i in enumerate(idx):
                self._cache[keys[i]] = (
                    float(res.centre_xy_m[j, 0]),
                    float(res.centre_xy_m[j, 1]),
                    float(res.height_m[j]),
                    float(res.std_m[j]),
                    bool(res.valid[j]),
                )
        self.misses += len(uniq)
        self.hits += len(keys) - len(uniq)
        rows = [self._cache[k] for k in keys]
        a = np.array([r[:4] for r in rows], dtype=float).reshape(-1, 4)
        return OrbitLookup(
            centre_xy_m=a[:, 0:2].copy(),
            height_m=a[:, 2].copy(),
            std_m=a[:, 3].copy(),
            valid=np.array([r[4] for r in rows], dtype=bool),
        )


@dataclass(slots=True)
class SimResult:
    """Samples every tick (the command is the one applied over [t, t + Ts))."""

    t_s: FloatArray  # (T,)
    convoy_xy_m: FloatArray  # (T, 2)
    states: FloatArray  # (2, T, 8) at the sample times
    commands: FloatArray  # (2, T, 3)
    orbit_centre_xy_m: FloatArray  # (T, 2) stage-0 orbit the guidance saw
    orbit_height_m: FloatArray  # (T,)
    orbit_valid: NDArray[np.bool_]  # (T,)
    status: list[list[str]]  # [uav][tick]
    solve_time_s: FloatArray  # (2, T)
    fine_xyz_m: FloatArray  # (2, T * substeps + 1, 3) the 50 Hz track
    guidance: str = ""
    counters: list[dict[str, int]] = field(default_factory=list)


def initial_states(
    centre_xy: FloatArray, height_m: float, radius_m: float, speed_m_s: float,
    phases_rad: Sequence[float] = (0.0, math.pi),
) -> list[FloatArray]:
    """UAVs on the orbit at the given phases, flying it counter-clockwise at the nominal
    turn rate."""
    out = []
    for ph in phases_rad:
        x = np.zeros(NX)
        x[0] = centre_xy[0] + radius_m * math.cos(ph)
        x[1] = centre_xy[1] + radius_m * math.sin(ph)
        x[2] = height_m
        x[3] = ph + math.pi / 2
        x[5] = speed_m_s
        x[6] = speed_m_s / radius_m
        out.append(x)
    return out


def run_closed_loop(
    guidances: Sequence[Guidance],
    route: ConvoyRoute,
    orbits: OrbitSource,
    params: Params,
    *,
    duration_s: float | None = None,
    no_fly: tuple[NoFlyZone, ...] = (),
    x0: Sequence[FloatArray] | None = None,
    dt_s: float = 0.02,
    share_plans: bool = True,
    progress: Callable[[int, int], None] | None = None,
) -> SimResult:
    """Fly the UAVs (one guidance each) along ``route`` for ``duration_s`` (default: the
    route's duration). ``share_plans=False`` flies each UAV alone (no pair plan)."""
    ts = params.nmpc.ts_s
    n_uav = len(guidances)
    if n_uav < 1:
        raise ValueError("need at least one guidance")
    horizon = guidances[0].horizon
    if any(g.horizon != horizon or abs(g.ts_s - ts) > 1e-12 for g in guidances):
        raise ValueError("all guidances must share the horizon and Ts of params.nmpc")
    sub = int(round(ts / dt_s))
    if sub < 1 or abs(sub * dt_s - ts) > 1e-9:
        raise ValueError(f"Ts = {ts} s must be a whole number of integration steps dt = {dt_s} s")
    dur = route.duration_s if duration_s is None else float(duration_s)
    n_ticks = int(round(dur / ts)) + 1
    r_d = params.orbit.r_d_m
    # stages 0..N of the horizon, then the climb preview's M stages past it (NMPC only)
    n_ahead = preview_stages(ts, params.nmpc.climb_preview_s)
    stage: FloatArray = ts * np.arange(horizon + 1 + n_ahead, dtype=float)
    if x0 is None:
        first = orbits.lookup(route.at(np.array([0.0])))
        if not bool(first.valid[0]):
            raise ValueError("no valid orbit at the route's start: cannot place the UAVs")
        x0 = initial_states(first.centre_xy_m[0], float(first.height_m[0]), r_d, params.uav.v0_m_s,
                            [2 * math.pi * i / n_uav for i in range(n_uav)])
    xs = [np.array(x, dtype=float) for x in x0]
    if len(xs) != n_uav:
        raise ValueError(f"{n_uav} guidances but {len(xs)} initial states")
    t_arr: FloatArray = ts * np.arange(n_ticks, dtype=float)
    states = np.zeros((n_uav, n_ticks, NX))
    cmds = np.zeros((n_uav, n_ticks, 3))
    oc = np.zeros((n_ticks, 2))
    oh = np.zeros(n_ticks)
    ov = np.zeros(n_ticks, dtype=bool)
    stat: list[list[str]] = [[] for _ in range(n_uav)]
    solve = np.zeros((n_uav, n_ticks))
    fine = np.zeros((n_uav, (n_ticks - 1) * sub + 1, 3))
    plans: list[PairPlan | None] = [None] * n_uav
    for i in range(n_ticks):
        t = float(t_arr[i])
        look, ahead = split_stages(orbits.lookup(route.at(t + stage)), horizon + 1)
        oc[i], oh[i], ov[i] = look.centre_xy_m[0], look.height_m[0], look.valid[0]
        outs = []
        for j, g in enumerate(guidances):
            pair = plans[(j + 1) % n_uav] if (share_plans and n_uav > 1) else None
            inp = GuidanceInput(vehicle_state(xs[j], t), look, r_d, pair, no_fly, ahead)
            outs.append(g.step(inp))
        for j, out in enumerate(outs):
            states[j, i] = xs[j]
            u = out.plan.controls[0]
            cmds[j, i] = u
            stat[j].append(out.status.value)
            solve[j, i] = out.solve_time_s
            plans[j] = out.plan.as_pair_plan()
            fine[j, i * sub] = xs[j][IX : IZ + 1]
            if i < n_ticks - 1:
                for s in range(sub):
                    xs[j] = rk4_step(xs[j], u, params.uav, dt_s)
                    fine[j, i * sub + s + 1] = xs[j][IX : IZ + 1]
        if progress is not None:
            progress(i + 1, n_ticks)
    counters = []
    for g in guidances:
        c = g.counters
        counters.append({f.name: int(getattr(c, f.name)) for f in fields(c)
                         if f.name != "solve_time_s"})
    return SimResult(
        t_s=t_arr,
        convoy_xy_m=route.at(t_arr),
        states=states,
        commands=cmds,
        orbit_centre_xy_m=oc,
        orbit_height_m=oh,
        orbit_valid=ov,
        status=stat,
        solve_time_s=solve,
        fine_xyz_m=fine,
        guidance=guidances[0].name,
        counters=counters,
    )


class SyntheticOrbitSource:
    """Orbits without a map, for tests and benchmarks: centre = convoy + ``offset_xy_m``,
    height ``height_m`` plus ``height_step_m`` wherever ``x > step_x_m`` (a building row),
    invalid where ``x`` is beyond ``invalid_x_m``."""

    def __init__(
        self,
        height_m: float = 60.0,
        offset_xy_m: tuple[float, float] = (0.0, 0.0),
        height_step_m: float = 0.0,
        step_x_m: float = math.inf,
        invalid_x_m: float = math.inf,
    ) -> None:
        self._h, self._off = height_m, np.asarray(offset_xy_m, dtype=float)
        self._dh, self._sx, self._ix = height_step_m, step_x_m, invalid_x_m

    def lookup(self, xy_m: FloatArray) -> OrbitLookup:
        xy = np.asarray(xy_m, dtype=float).reshape(-1, 2)
        h = np.where(xy[:, 0] > self._sx, self._h + self._dh, self._h)
        valid = xy[:, 0] <= self._ix
        c = xy + self._off
        c[~valid] = np.nan
        h = np.where(valid, h, np.nan)
        return OrbitLookup(centre_xy_m=c, height_m=h, std_m=np.zeros(len(xy)), valid=valid)


def straight_route(speed_m_s: float, duration_s: float, start_xy: tuple[float, float] = (0.0, 0.0),
                   heading_rad: float = 0.0) -> ConvoyRoute:
    """A straight convoy route (tests and benchmarks)."""
    t = np.linspace(0.0, duration_s, max(2, int(duration_s) + 1))
    d = np.array([math.cos(heading_rad), math.sin(heading_rad)])
    return ConvoyRoute(t_s=t, xy_m=np.asarray(start_xy) + np.outer(speed_m_s * t, d), name="straight")
