"""The NMPC on synthetic orbits: real CasADi solvers, closed loop on the kinematic model."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from companion.datatypes import OrbitLookup
from companion.guidance import GuidanceError, GuidanceInput, GuidanceStatus, NoFlyZone, PairPlan
from companion.model import rk4_step, vehicle_state
from companion.nmpc import Nmpc
from sim.kinematic import SyntheticOrbitSource, initial_states, run_closed_loop, straight_route


def _orbits(n: int, centre=(0.0, 0.0), h=60.0) -> OrbitLookup:
    return OrbitLookup(np.tile(centre, (n + 1, 1)), np.full(n + 1, h), np.zeros(n + 1), np.ones(n + 1, bool))


@pytest.fixture(scope="module")
def nmpc(params) -> Nmpc:
    return Nmpc(params, backend="interpreted")


@pytest.fixture(scope="module")
def compiled(params) -> Nmpc:
    m = Nmpc(params, backend="auto")
    if m.backend != "codegen":
        pytest.skip(f"no generated solver: {m.backend_note}")
    return m


def _inp(params, x, t=0.0, pair=None, no_fly=(), orbits=None) -> GuidanceInput:
    n = params.nmpc.horizon
    return GuidanceInput(vehicle_state(x, t), orbits or _orbits(n), params.orbit.r_d_m, pair, no_fly)


def test_on_orbit_at_the_right_phase_stays_there(params) -> None:
    route = straight_route(0.0, 20.0)
    src = SyntheticOrbitSource(60.0)
    res = run_closed_loop([Nmpc(params, backend="interpreted"), Nmpc(params, backend="interpreted")], route, src, params)
    rel = res.fine_xyz_m[:, :, :2]
    r = np.hypot(rel[..., 0], rel[..., 1])
    assert np.abs(r - params.orbit.r_d_m).max() < 0.5
    assert np.abs(res.fine_xyz_m[:, :, 2] - 60.0).max() < 0.05
    ph = np.arctan2(res.states[:, :, 1], res.states[:, :, 0])
    sep = np.abs(((ph[0] - ph[1]) % (2 * math.pi)) - math.pi)
    assert np.degrees(sep).max() < 2.0
    assert all(s == "ok" for s in res.status[0] + res.status[1])


def test_converges_onto_a_moving_orbit_from_off_orbit(params) -> None:
    route = straight_route(5.0, 25.0)
    src = SyntheticOrbitSource(70.0, offset_xy_m=(10.0, -5.0))
    x0 = initial_states(np.array([-30.0, 20.0]), 50.0, 30.0, 20.0)
    res = run_closed_loop([Nmpc(params, backend="interpreted"), Nmpc(params, backend="interpreted")], route, src, params, x0=x0)
    rel = res.states[:, :, :2] - res.orbit_centre_xy_m[None]
    err = np.abs(np.hypot(rel[..., 0], rel[..., 1]) - params.orbit.r_d_m)
    assert err[:, 0].max() > 15.0  # it did start far off
    assert err[:, -6:].mean() < 6.0
    assert np.abs(res.states[:, -6:, 2] - 70.0).mean() < 1.0


def _head_on(params, r_c: float) -> float:
    """Two NMPC UAVs on two orbits touching at (r_d, 0), both counter-clockwise, so they
    meet head-on at the touching point at t = 5 s if nobody gives way. Each gets the other's
    last plan, as in flight. Returns the smallest 3-D distance seen (50 Hz)."""
    # the phase term is off (p_d = q_d = 0): only the separation constraint keeps them apart
    p = dataclasses.replace(params, nmpc=dataclasses.replace(params.nmpc, r_c_m=r_c, p_d=0.0, q_d=0.0))
    n, ts, r_d, v = p.nmpc.horizon, p.nmpc.ts_s, p.orbit.r_d_m, p.uav.v0_m_s
    centres = [np.zeros(2), np.array([2 * r_d, 0.0])]
    th = v / r_d * 5.0
    xs = [initial_states(centres[0], 60.0, r_d, v, (-th,))[0], initial_states(centres[1], 60.0, r_d, v, (math.pi - th,))[0]]
    ms = [Nmpc(p, backend="interpreted"), Nmpc(p, backend="interpreted")]
    plans = [None, None]
    dmin = np.inf
    for k in range(24):
        t = k * ts
        outs = [ms[i].step(_inp(p, xs[i], t=t, pair=plans[1 - i], orbits=_orbits(n, tuple(centres[i])))) for i in range(2)]
        plans = [o.plan.as_pair_plan() for o in outs]
        for _ in range(25):
            xs = [rk4_step(xs[i], outs[i].plan.controls[0], p.uav, 0.02) for i in range(2)]
            dmin = min(dmin, float(np.linalg.norm(xs[0][:3] - xs[1][:3])))
    return dmin


def test_separation_holds_head_on(params) -> None:
    assert _head_on(params, params.nmpc.r_c_m) >= 0.97 * params.nmpc.r_c_m


def test_head_on_case_would_collide_without_the_separation_constraint(params) -> None:
    # the same case with r_c = 1 m passes much closer than r_c: the test above can fail
    assert _head_on(params, 1.0) < 0.2 * params.nmpc.r_c_m


def test_no_fly_zone_is_never_entered(params) -> None:
    zone = NoFlyZone(45.0, 0.0, 20.0)  # sits on the orbit
    res = run_closed_loop([Nmpc(params, backend="interpreted"), Nmpc(params, backend="interpreted")], straight_route(0.0, 20.0), SyntheticOrbitSource(60.0), params,
                          no_fly=(zone,), x0=initial_states(np.zeros(2), 60.0, 45.0, 20.0, (math.pi / 2, -math.pi / 2)))
    d = np.hypot(res.fine_xyz_m[..., 0] - 45.0, res.fine_xyz_m[..., 1])
    assert d.min() >= zone.radius_m
    # and it did get close: the zone shaped the path
    assert d.min() < zone.radius_m + 15.0


def test_no_fly_zone_past_the_horizon_is_not_a_trap(params) -> None:
    """A zone met while the orbit drops 50 m: the 3 s horizon alone let the UAV fly into a
    corner from which no turn missed the zone (found on held-out routes with a zone,
    ``python -m sim.bench heldout``); the terminal safe turn keeps a way out. Flown with
    Table I's radius and turn weights, with which the scenario is a trap (the defaults' 3x
    radius weight happens to steer clear of this one)."""
    params = dataclasses.replace(params, nmpc=dataclasses.replace(
        params.nmpc, p_r=200.0, q_r=200.0 / 6, r_wchi=50.0))
    zone = NoFlyZone(120.0, 45.0, 20.0)
    src = SyntheticOrbitSource(80.0, height_step_m=-50.0, step_x_m=60.0)
    x0 = initial_states(np.zeros(2), 80.0, 45.0, 20.0, (math.pi / 2, -math.pi / 2))

    def clearance(terminal_turn: bool, zone_escape: bool = False) -> float:
        gs = [Nmpc(params, terminal_turn=terminal_turn, zone_escape=zone_escape,
                   backend="interpreted") for _ in range(2)]
        res = run_closed_loop(gs, straight_route(10.0, 20.0), src, params, no_fly=(zone,), x0=x0)
        assert all(g.counters.fallback_shift + g.counters.fallback_lvfg == 0 for g in gs)
        d = np.hypot(res.fine_xyz_m[..., 0] - zone.centre_x_m, res.fine_xyz_m[..., 1] - zone.centre_y_m)
        escapes.append(sum(g.counters.zone_escapes for g in gs))
        if not zone_escape:
            assert all(g.counters.zone_escape_tries == 0 for g in gs)
        return float(d.min() - zone.radius_m)

    escapes: list[int] = []
    assert clearance(True) >= 0.0
    assert clearance(False) < -1.0  # the scenario is a trap without it
    # (and the zone escape, a re-solve from the other full turn when a plan enters a zone,
    # finds the way out on its own: the two guards overlap here)
    assert clearance(False, zone_escape=True) >= 0.0
    assert escapes[-1] > 0  # it was the escape that turned away


def test_no_fly_slack_is_not_bought_by_the_path_angle(params, nmpc) -> None:
    """Each soft-constraint group has its own slack: a stage that pays to exceed gamma_max
    does not relax its no-fly zones. With one shared slack per stage it did, for free: the
    zone below is violated by less (normalised) than the path angle, and cost nothing."""
    from companion.model import rollout

    x = initial_states(np.zeros(2), 60.0, 45.0, 20.0)[0]
    x[4] = 0.4  # path angle held above gamma_max = 0.25 at every stage by these controls
    u = np.tile([20.0, 20.0 / 45.0, 0.0], (params.nmpc.horizon, 1))
    at2 = rollout(x, u, params.uav, params.nmpc.ts_s, "lag_simpson")[2]
    zone = NoFlyZone(float(at2[0]), float(at2[1]), 10.0)  # stage 2 sits at its centre
    free = nmpc.cost_of(_inp(params, x), u)
    with_zone = nmpc.cost_of(_inp(params, x, no_fly=(zone,)), u)
    assert with_zone > free + params.nmpc.mu_c  # the zone's violation is paid for


def test_no_fly_violations_are_paid_at_every_stage(params, nmpc) -> None:
    """Zones have a slack per stage: entering a zone at two stages costs more than at one.
    With one slack per group over the horizon the second stage's entry was free, and on
    held-out routes the UAV entered a zone by 13.9 m (docs/benchmarks.md)."""
    from companion.model import rollout

    x = initial_states(np.zeros(2), 60.0, 45.0, 20.0)[0]
    u = np.tile([20.0, 20.0 / 45.0, 0.0], (params.nmpc.horizon, 1))
    path = rollout(x, u, params.uav, params.nmpc.ts_s, "lag_simpson")
    one = NoFlyZone(float(path[2][0]), float(path[2][1]), 8.0)  # stage 2 at its centre
    two = NoFlyZone(float(path[5][0]), float(path[5][1]), 8.0)  # and stage 5
    c_one = nmpc.cost_of(_inp(params, x, no_fly=(one,)), u)
    c_both = nmpc.cost_of(_inp(params, x, no_fly=(one, two)), u)
    assert c_both > c_one + params.nmpc.mu_c


def test_without_zone_slots_it_flies_the_same_plan(params, nmpc) -> None:
    """``max_no_fly = 0`` (the companion's build: no zone input on the board) drops the
    zone constraints and slacks, and with no zone given solves the same problem."""
    lean = Nmpc(params, max_no_fly=0, backend="interpreted")
    inp, plan = _same_plan(params, lean, nmpc)
    assert lean.cost_of(inp, plan.controls) == pytest.approx(nmpc.cost_of(inp, plan.controls))
    with pytest.raises(GuidanceError, match="max_no_fly"):
        lean.step(_inp(params, plan.states[0], no_fly=(NoFlyZone(0.0, 0.0, 10.0),)))


class _StoppedSolver:
    """The real solver, whose result is reported with its slacks out of step with its
    controls (primal violation 0.01), as sqpmethod sometimes stops with a zone active;
    ``controls`` replaces the iterate's controls."""

    def __init__(self, fn, nu_n: int, controls=None) -> None:
        self.fn, self.nu_n, self.controls = fn, nu_n, controls

    def call(self, args):
        import casadi as ca

        y = np.array(self.fn.call(args)[0].nonzeros())
        y[-1] = 0.01
        if self.controls is not None:
            y[: self.nu_n] = np.asarray(self.controls).reshape(-1)
        return [ca.DM(y)]


def test_a_stopped_solve_is_kept_when_it_beats_the_shifted_plan(params) -> None:
    x = initial_states(np.zeros(2), 60.0, 45.0, 20.0)[0]
    zone = NoFlyZone(28.3, 35.0, 12.0)  # on the orbit, 2 s ahead
    m = Nmpc(params, backend="interpreted")
    n = params.nmpc.horizon
    first = m.step(_inp(params, x, no_fly=(zone,)))  # a converged plan to shift later
    assert first.status is GuidanceStatus.OK
    x1 = first.plan.states[1]
    m._fn = _StoppedSolver(m._fn, 3 * n)
    kept = m.step(_inp(params, x1, t=0.5, no_fly=(zone,)))
    assert kept.status is GuidanceStatus.SUBOPTIMAL and "slacks recomputed" in kept.detail
    assert m.counters.failed == 0
    # ...and dropped for the shifted plan when its true cost is worse: full speed, a hard
    # right turn, straight through the zone's side of the orbit
    m._fn = _StoppedSolver(m._fn.fn, 3 * n, np.tile([30.0, -0.6, 0.15], (n, 1)))
    dropped = m.step(_inp(params, kept.plan.states[1], t=1.0, no_fly=(zone,)))
    assert dropped.status is GuidanceStatus.FALLBACK_SHIFT and m.counters.failed == 1
    np.testing.assert_allclose(dropped.plan.controls[:-1], kept.plan.controls[1:])


def _same_plan(params, one: Nmpc, other: Nmpc):
    """Both solve one input with a pair plan to the same controls; (input, one's plan)."""
    x = initial_states(np.zeros(2), 55.0, 40.0, 20.0)[0]
    inp = _inp(params, x, pair=PairPlan(0.0, 0.5, np.array([[-45.0, 0.0, 60.0]] * 7)))
    a, b = one.step(inp), other.step(inp)
    one.reset()
    other.reset()
    assert a.status is GuidanceStatus.OK and b.status is GuidanceStatus.OK
    np.testing.assert_allclose(a.plan.controls, b.plan.controls, atol=1e-5)
    return inp, a.plan


def test_codegen_and_interpreted_agree(params, nmpc, compiled) -> None:
    _same_plan(params, compiled, nmpc)


def test_solution_matches_tightly_converged_ipopt(params, nmpc) -> None:
    x = initial_states(np.zeros(2), 50.0, 52.0, 18.0)[0]
    inp = _inp(params, x)
    fast = nmpc.step(inp)
    nmpc.reset()
    ref = Nmpc(params, solver="ipopt", tol=1e-10, backend="interpreted").step(inp)
    assert fast.cost == pytest.approx(ref.cost, rel=1e-5)
    assert nmpc.cost_of(inp, fast.plan.controls) == pytest.approx(fast.cost, rel=1e-6)


def test_warm_start_is_the_shifted_plan(params) -> None:
    m = Nmpc(params, backend="interpreted")
    x = initial_states(np.zeros(2), 60.0, 45.0, 20.0)[0]
    out = m.step(_inp(params, x))
    assert np.allclose(m._warm_start(_inp(params, out.plan.states[1], t=0.5)), np.vstack([out.plan.controls[1:], out.plan.controls[-1:]]))
    m.reset()
    assert np.allclose(m._warm_start(_inp(params, x)), m.initial_guess(params.orbit.r_d_m))
    assert np.allclose(m.initial_guess(45.0)[0], [20.0, 20.0 / 45.0, 0.0])


def test_late_solve_falls_back_to_shifted_plan_then_lvfg(params) -> None:
    clock = {"t": 0.0, "step": 0.0}

    def timer() -> float:
        clock["t"] += clock["step"]
        return clock["t"]

    m = Nmpc(params, timer=timer, deadline_s=0.1)
    x = initial_states(np.zeros(2), 60.0, 45.0, 20.0)[0]
    first = m.step(_inp(params, x))
    assert first.status is GuidanceStatus.OK
    clock["step"] = 1.0  # every timer read now advances 1 s: every solve is late
    outs = [m.step(_inp(params, first.plan.states[1], t=0.5 * k)) for k in range(1, 8)]
    kinds = [o.status for o in outs]
    n = params.nmpc.horizon
    assert kinds[: n - 1] == [GuidanceStatus.FALLBACK_SHIFT] * (n - 1)
    assert kinds[n - 1] is GuidanceStatus.FALLBACK_LVFG
    assert m.counters.late == 7 and m.counters.fallback_shift == n - 1 and m.counters.fallback_lvfg >= 1
    np.testing.assert_allclose(outs[0].plan.controls[0], first.plan.controls[1])


def test_failed_solve_falls_back_and_is_counted(params) -> None:
    m = Nmpc(params, backend="interpreted")
    x = initial_states(np.zeros(2), 60.0, 45.0, 20.0)[0]
    real = m._fn

    class Broken:
        def call(self, args):  # a solver returning NaN (what a diverged solve gives)
            out = real.call(args)
            return [out[0] * np.nan]

    m._fn = Broken()
    out = m.step(_inp(params, x))
    assert out.status is GuidanceStatus.FALLBACK_LVFG and m.counters.failed == 1
    assert np.all(np.isfinite(out.plan.controls))


def test_invalid_stage_orbits_are_held_and_none_valid_loiters(params, nmpc) -> None:
    n = params.nmpc.horizon
    o = _orbits(n)
    valid = np.ones(n + 1, bool)
    valid[3:] = False
    c = o.centre_xy_m.copy()
    c[3:] = np.nan
    part = OrbitLookup(c, np.where(valid, 60.0, np.nan), o.std_m, valid)
    x = initial_states(np.zeros(2), 60.0, 45.0, 20.0)[0]
    out = nmpc.step(_inp(params, x, orbits=part))
    assert out.status is GuidanceStatus.OK and nmpc.counters.orbit_filled >= n - 2
    none = OrbitLookup(c * np.nan, np.full(n + 1, np.nan), o.std_m, np.zeros(n + 1, bool))
    nmpc.reset()
    out = nmpc.step(_inp(params, x, orbits=none))
    assert out.status is GuidanceStatus.NO_ORBIT
    nmpc.reset()


@pytest.mark.parametrize(
    "bad",
    [
        lambda p, n: _inp(p, np.array([np.nan, 0, 60, 0, 0, 20, 0, 0.0])),
        lambda p, n: GuidanceInput(vehicle_state(np.array([0, 0, 60, 0, 0, 20, 0, 0.0]), 0.0), _orbits(n - 1), 45.0),
        lambda p, n: GuidanceInput(vehicle_state(np.array([0, 0, 60, 0, 0, 20, 0, 0.0]), 0.0), _orbits(n), -1.0),
        lambda p, n: _inp(p, np.array([0, 0, 60, 0, 0, 20, 0, 0.0]), no_fly=tuple(NoFlyZone(0, 0, 5) for _ in range(9))),
    ],
)
def test_bad_inputs_are_rejected(params, nmpc, bad) -> None:
    with pytest.raises(GuidanceError):
        nmpc.step(bad(params, params.nmpc.horizon))


def test_bad_guess_is_rejected(params, nmpc) -> None:
    x = np.array([0, 0, 60, 0, 0, 20, 0, 0.0])
    with pytest.raises(GuidanceError, match="guess"):
        nmpc.step(_inp(params, x), guess=np.zeros((2, 3)))
    with pytest.raises(GuidanceError, match="guess"):
        nmpc.step(_inp(params, x), guess=np.full((params.nmpc.horizon, 3), np.nan))
    out = nmpc.step(_inp(params, x), guess=np.tile([25.0, 0.1, 0.0], (params.nmpc.horizon, 1)))
    nmpc.reset()
    assert out.status is GuidanceStatus.OK


def test_bad_construction_is_rejected(params) -> None:
    with pytest.raises(ValueError, match="solver"):
        Nmpc(params, solver="snopt")
    with pytest.raises(ValueError, match="qpsol"):
        Nmpc(params, qpsol="cplex")
    with pytest.raises(ValueError, match="horizon"):
        Nmpc(params, horizon=0)
    with pytest.raises(ValueError, match="backend"):
        Nmpc(params, backend="gpu")
    with pytest.raises(ValueError, match="integrator"):
        Nmpc(params, integrator="euler2")
    with pytest.raises(ValueError, match="hessian"):
        Nmpc(params, hessian="bfgs")
    with pytest.raises(ValueError, match="max_no_fly"):
        Nmpc(params, max_no_fly=-1)
    with pytest.raises(RuntimeError, match="sqpmethod"):
        Nmpc(params, solver="ipopt", backend="codegen")
    with pytest.raises(GuidanceError):
        NoFlyZone(0.0, 0.0, -3.0)
    with pytest.raises(GuidanceError):
        PairPlan(0.0, 0.5, np.zeros((3, 2)))


def test_pair_plan_positions_interpolate_extrapolate_and_hold() -> None:
    pp = PairPlan(10.0, 0.5, np.array([[0.0, 0.0, 50.0], [10.0, 0.0, 50.0], [20.0, 5.0, 52.0]]))
    got = pp.positions_at(np.array([9.0, 10.0, 10.25, 11.0, 11.5]))
    np.testing.assert_allclose(got, [[0, 0, 50], [0, 0, 50], [5, 0, 50], [20, 5, 52], [30, 10, 54]])
    one = PairPlan(0.0, 0.5, np.array([[1.0, 2.0, 3.0]]))
    np.testing.assert_allclose(one.positions_at(np.array([0.0, 7.0])), [[1, 2, 3], [1, 2, 3]])


def test_desired_separation_comes_from_params(params) -> None:
    p = dataclasses.replace(params, mission=dataclasses.replace(params.mission, desired_separation_rad=math.pi / 2))
    x0 = initial_states(np.zeros(2), 60.0, p.orbit.r_d_m, p.uav.v0_m_s, (0.0, math.radians(150.0)))
    res = run_closed_loop([Nmpc(p, backend="interpreted"), Nmpc(p, backend="interpreted")], straight_route(0.0, 30.0),
                          SyntheticOrbitSource(60.0), p, x0=x0)
    ph = np.arctan2(res.states[:, :, 1], res.states[:, :, 0])
    delta = np.degrees(np.abs((ph[0] - ph[1] + math.pi) % (2 * math.pi) - math.pi))
    assert delta[0] == pytest.approx(150.0, abs=1.0)
    assert np.abs(delta[-10:] - 90.0).max() < 15.0


def test_no_compiler_falls_back_to_the_interpreter(params, monkeypatch) -> None:
    import companion.nmpc_codegen as cg

    monkeypatch.setattr(cg, "compiler", lambda: None)
    m = Nmpc(params)
    assert m.backend == "interpreted" and "no C compiler" in m.backend_note
    with pytest.raises(cg.CodegenError, match="no C compiler"):
        Nmpc(params, backend="codegen")


def test_unwritable_cache_falls_back_to_the_interpreter(params, tmp_path) -> None:
    blocker = tmp_path / "cache"
    blocker.write_text("a file where the cache folder should be")
    m = Nmpc(params, cache_dir=blocker / "nmpc")
    assert m.backend == "interpreted" and "code generation unavailable" in m.backend_note
    x = initial_states(np.zeros(2), 60.0, 45.0, 20.0)[0]
    assert m.step(_inp(params, x)).status is GuidanceStatus.OK


def test_long_horizon_auto_stays_interpreted(params) -> None:
    m = Nmpc(params, horizon=13)
    assert m.backend == "interpreted" and "N = 13" in m.backend_note
