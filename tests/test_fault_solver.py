"""Solver faults (sim/faults.py) injected into the REAL NMPC inside the real companion loop
on a ManualClock: a forced failure and an overrun each fall back within the SAME tick
(a command is still sent that tick, inside the envelope), the supervisor says DEGRADED /
solver_fallback for that tick, and the loop returns to ENGAGED with the NMPC after."""

from __future__ import annotations

import io
import json
import time

import pytest

from companion.adapters import make_adapter
from companion.clock import ManualClock
from companion.datatypes import VehicleState
from companion.guidance import GuidanceStatus
from companion.loop import Companion
from companion.lvfg import Lvfg
from companion.nmpc import Nmpc
from companion.supervisor import State
from sim.faults import FaultPlan, FaultyGuidance, InjectedSolverFailure, LateTimer
from tests._companion_peer import ORIGIN
from tests.test_companion_loop import FakeBus, FakeLink, Orbits, feed
from tests.test_envelope_clamp import CheckingPort

FAIL_AT, OVERRUN_AT = 4, 7


class CheckedLink(FakeLink):
    """The loop tests' fake link, every value also checked against the envelope."""

    def __init__(self, clock, params) -> None:
        super().__init__(clock)
        self.check = CheckingPort(params, [0.0])

    def command_int(self, *a, **k):
        self.check.z[0] = self.vs.z_m
        self.check.command_int(*a, **k)
        return super().command_int(*a, **k)

    def set_attitude_target(self, *a, **k):
        self.check.set_attitude_target(*a, **k)
        return super().set_attitude_target(*a, **k)


@pytest.fixture(scope="module")
def nmpc_and_timer(params):
    timer = LateTimer(time.perf_counter)
    return Nmpc(params, timer=timer), timer


def _run(params, nmpc, timer, plan: FaultPlan, n: int = 12):
    nmpc.reset()
    clock = ManualClock(100.0)
    link = CheckedLink(clock, params)
    link.vs = VehicleState(stamp_s=100.0, x_m=-60.0, y_m=30.0, z_m=75.0, chi_rad=1.5708,
                           gamma_rad=0.0, airspeed_m_s=20.0, mode="GUIDED", armed=True)
    bus = FakeBus()
    log = io.StringIO()
    g = FaultyGuidance(nmpc, plan, advance_clock=clock.advance, late_timer=timer)
    comp = Companion(params, uav_id="uav1", orbits=Orbits(), guidance=g, fallback=Lvfg(params),
                     link=link, make_adapter=lambda k: make_adapter(k, link, params, ORIGIN),
                     clock=clock, bus=bus, log_file=log, approach_m=1e6)
    rows = []
    for _ in range(n):
        feed(bus, clock)
        c0 = comp.counters.commands
        d = comp.tick()
        rows.append((d.state, set(d.reasons), comp.last_output.status if comp.last_output
                     else None, comp.counters.commands - c0))
        clock.advance(params.companion.tick_s)
    lines = [json.loads(x) for x in log.getvalue().splitlines()]
    return comp, g, rows, lines


def test_forced_failure_falls_back_in_the_same_tick(params, nmpc_and_timer):
    nmpc, timer = nmpc_and_timer
    comp, g, rows, lines = _run(params, nmpc, timer, FaultPlan(fail_calls=frozenset({FAIL_AT})))
    assert g.faults.failed == 1 and comp.counters.guidance_errors == 1
    state, reasons, status, sent = rows[FAIL_AT]
    assert status == GuidanceStatus.FALLBACK_LVFG and sent == 1  # commanded that very tick
    assert state == State.DEGRADED and "solver_fallback" in reasons
    assert lines[FAIL_AT]["guidance"] == "fallback_lvfg" and lines[FAIL_AT]["sent"]
    assert "LVFG" in lines[FAIL_AT]["detail"]  # the tick log says why (the fallback's reason)
    assert lines[FAIL_AT - 1]["detail"].startswith("kkt")  # and how well the NMPC converged
    before, after = rows[FAIL_AT - 1], rows[FAIL_AT + 1]
    assert before[0] == State.ENGAGED and after[0] == State.ENGAGED  # back on the NMPC
    assert after[2] in (GuidanceStatus.OK, GuidanceStatus.SUBOPTIMAL)
    assert all(r[3] == 1 for r in rows)  # not one tick without a command
    assert len(lines) == len(rows) and [x["tick"] for x in lines] == list(range(1, 13))


def test_overrun_falls_back_in_the_same_tick_and_is_counted(params, nmpc_and_timer):
    nmpc, timer = nmpc_and_timer
    late0 = nmpc.counters.late
    comp, g, rows, lines = _run(params, nmpc, timer,
                                FaultPlan(overrun_calls=frozenset({OVERRUN_AT})))
    assert g.faults.overran == 1 and nmpc.counters.late == late0 + 1
    state, reasons, status, sent = rows[OVERRUN_AT]
    # the NMPC itself sees it was late and shifts its last plan (or LVFG): same tick
    assert status in (GuidanceStatus.FALLBACK_SHIFT, GuidanceStatus.FALLBACK_LVFG) and sent == 1
    assert state == State.DEGRADED and "solver_fallback" in reasons
    assert comp.counters.overruns == 1  # the loop measured the overrun on its clock
    assert lines[OVERRUN_AT]["elapsed_s"] > params.companion.tick_s
    assert rows[OVERRUN_AT + 1][0] == State.ENGAGED
    assert all(r[3] == 1 for r in rows)


def test_seeded_random_faults_are_deterministic_and_never_skip_a_command(params,
                                                                        nmpc_and_timer):
    nmpc, timer = nmpc_and_timer
    plan = FaultPlan(fail_p=0.3, overrun_p=0.2, seed=42)
    _, g1, rows1, _ = _run(params, nmpc, timer, plan, n=10)
    _, g2, rows2, _ = _run(params, nmpc, timer, plan, n=10)
    assert g1.faults.log == g2.faults.log and g1.faults.failed + g1.faults.overran >= 2
    assert all(r[3] == 1 for r in rows1 + rows2)
    with pytest.raises(ValueError):
        FaultPlan(fail_p=1.5)
    with pytest.raises(InjectedSolverFailure):
        FaultyGuidance(nmpc, FaultPlan(fail_calls=frozenset({0}))).step(None)  # type: ignore[arg-type]


def test_a_plan_the_loop_did_not_fly_is_not_shifted_by_the_next_fallback(params, nmpc_and_timer):
    """A suboptimal iterate the loop refused (it flew LVFG instead) still warm-starts the next
    solve, but a failed solve after it falls back to LVFG, not to shifting a plan the UAV
    never followed (a SITL run with such shifts flew into a no-fly zone)."""
    from companion.datatypes import Orbit
    from companion.guidance import GuidanceInput
    from companion.loop_ports import fixed_lookup

    nmpc, timer = nmpc_and_timer
    n = nmpc.horizon
    orbits = fixed_lookup(Orbit(0.0, 0.0, 80.0, params.orbit.r_d_m), n + 1)

    def inp(t: float) -> GuidanceInput:
        return GuidanceInput(VehicleState(stamp_s=t, x_m=params.orbit.r_d_m, y_m=0.0, z_m=80.0,
                                          chi_rad=1.5708, gamma_rad=0.0, airspeed_m_s=20.0),
                             orbits, params.orbit.r_d_m)

    for refused, want in ((False, GuidanceStatus.FALLBACK_SHIFT),
                          (True, GuidanceStatus.FALLBACK_LVFG)):
        nmpc.reset()
        timer.disarm()
        assert nmpc.step(inp(100.0)).status in (GuidanceStatus.OK, GuidanceStatus.SUBOPTIMAL)
        if refused:
            nmpc.not_flown()
        timer.arm(0.7)  # the next solve is late
        assert nmpc.step(inp(100.5)).status == want
        timer.disarm()
