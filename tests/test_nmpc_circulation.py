"""Wrong-way circulation: the ratio, the smooth hinge, the monitor, and the NMPC's recovery
in closed loop (real CasADi solvers, the kinematic backend)."""

from __future__ import annotations

import dataclasses
import math

import casadi as ca
import numpy as np
import pytest

from companion.circulation import (
    MAX_CENTRE_SPEED_M_S,
    CirculationMonitor,
    centre_velocity,
    circulation_ratio,
    circulation_shortfall,
)
from companion.model import NX
from companion.nmpc import Nmpc
from companion.params import ParamsError, params_from_mapping
from sim.kinematic import SyntheticOrbitSource, initial_states, run_closed_loop, straight_route

R_D = 45.0
V0 = 20.0


def _state(x: float, y: float, chi: float, v: float = V0, gamma: float = 0.0) -> np.ndarray:
    s = np.zeros(NX)
    s[0], s[1], s[2], s[3], s[4], s[5] = x, y, 60.0, chi, gamma, v
    return s


def clockwise_states(centre, h, r, v, phases) -> list[np.ndarray]:
    """On the orbit at the given phases, circling it the wrong way (clockwise)."""
    out = []
    for ph in phases:
        x = _state(centre[0] + r * math.cos(ph), centre[1] + r * math.sin(ph), ph - math.pi / 2, v)
        x[2] = h
        x[6] = -v / r
        out.append(x)
    return out


def _ratio(x: np.ndarray, cx=0.0, cy=0.0, vcx=0.0, vcy=0.0) -> float:
    return float(circulation_ratio(x, cx, cy, vcx, vcy, R_D, V0))


# ---------------------------------------------------------------- the ratio and the hinge
def test_ratio_is_plus_one_ccw_minus_one_cw_and_zero_at_the_centre() -> None:
    for ph in np.linspace(0, 2 * math.pi, 7):
        p = (R_D * math.cos(ph), R_D * math.sin(ph))
        assert _ratio(_state(*p, ph + math.pi / 2)) == pytest.approx(1.0)
        assert _ratio(_state(*p, ph - math.pi / 2)) == pytest.approx(-1.0)
        assert _ratio(_state(*p, ph)) == pytest.approx(0.0, abs=1e-12)  # flying outwards
    assert _ratio(_state(0.0, 0.0, 1.0)) == 0.0
    # far away it stays bounded (sqrt 2 x the speed ratio at most)
    assert abs(_ratio(_state(5000.0, 0.0, math.pi / 2))) < math.sqrt(2.0) + 1e-9
    # the course counts, not the speed or path angle: slowing down cannot dodge the term
    for v, gam in ((10.0, 0.0), (30.0, 0.2)):
        assert _ratio(_state(R_D, 0.0, -math.pi / 2, v=v, gamma=gam)) == pytest.approx(-1.0)


def test_ratio_is_relative_to_the_moving_centre() -> None:
    # east of the centre heading north at v0 while the centre itself moves north at v0:
    # no circulation about the moving orbit
    x = _state(R_D, 0.0, math.pi / 2)
    assert _ratio(x, vcy=V0) == pytest.approx(0.0, abs=1e-12)
    assert _ratio(x, vcy=-V0) == pytest.approx(2.0)


def test_casadi_and_float_forms_agree() -> None:
    rng = np.random.default_rng(3)
    xs = ca.SX.sym("x", NX)
    c = ca.SX.sym("c", 4)
    f = ca.Function("a", [xs, c], [circulation_shortfall(
        circulation_ratio(xs, c[0], c[1], c[2], c[3], R_D, V0, ca), ca)])
    for _ in range(20):
        x = _state(*rng.uniform(-80, 80, 2), rng.uniform(-4, 4), rng.uniform(10, 30), rng.uniform(-0.3, 0.3))
        cc = rng.uniform(-10, 10, 4)
        want = circulation_shortfall(float(circulation_ratio(x, *cc, R_D, V0)))
        assert float(f(x, cc)) == pytest.approx(want, rel=1e-12, abs=1e-14)


def test_hinge_is_about_max_of_zero_and_minus_a_and_smooth() -> None:
    assert circulation_shortfall(1.0) < 0.003
    assert circulation_shortfall(-1.0) == pytest.approx(1.0, abs=0.003)
    assert 0.0 < circulation_shortfall(0.0) < 0.06
    a = np.linspace(-2, 2, 401)
    s = np.array([circulation_shortfall(float(v)) for v in a])
    assert np.all(np.diff(s) < 0)  # decreasing everywhere: always a gradient towards CCW
    assert np.all(s > 0)


def test_centre_velocity_is_the_horizon_mean_capped_and_safe() -> None:
    c = np.array([[0.0, 0.0], [3.0, 0.0], [6.0, 0.0], [9.0, 4.0]])
    np.testing.assert_allclose(centre_velocity(c, 0.5), [6.0, 8.0 / 3.0])
    jump = np.array([[0.0, 0.0], [0.0, 0.0], [200.0, 0.0]])
    v = centre_velocity(jump, 0.5)
    assert np.hypot(*v) == pytest.approx(MAX_CENTRE_SPEED_M_S) and v[0] > 0
    np.testing.assert_array_equal(centre_velocity(np.array([[1.0, 2.0]]), 0.5), [0.0, 0.0])
    np.testing.assert_array_equal(centre_velocity(np.array([[0.0, 0.0], [np.nan, 1.0]]), 0.5), [0.0, 0.0])


# ---------------------------------------------------------------- the monitor
def test_monitor_starts_after_wrong_way_s_and_ends_with_hysteresis() -> None:
    m = CirculationMonitor(wrong_way_s=2.0, wrong_way_ratio=0.25, max_gap_s=1.5)
    t = 0.0
    seen = []
    for a in [-1.0] * 5:  # 0, 0.5, ..., 2.0 s
        seen.append(m.update(t, a))
        t += 0.5
    assert seen == [False, False, False, False, True] and m.started and m.recoveries == 1
    # in the dead band (|a| < ratio) nothing changes; the right way for 2 s ends it
    assert m.update(t, 0.1) and not m.started
    t += 0.5
    ends = []
    for _ in range(5):
        ends.append(m.update(t, 0.9))
        t += 0.5
    assert ends == [True, True, True, False, False]
    # a short wrong-way dip does not start another recovery
    for a in (-1.0, -1.0, 0.5, -1.0, -1.0):
        assert not m.update(t, a)
        t += 0.5
    assert m.recoveries == 1


def test_monitor_gap_or_stamp_going_back_restarts_the_timing() -> None:
    m = CirculationMonitor(wrong_way_s=2.0, wrong_way_ratio=0.25, max_gap_s=1.5)
    for t in (0.0, 0.5, 1.0, 1.5):
        m.update(t, -1.0)
    assert not m.update(10.0, -1.0)  # 8.5 s of silence is not wrong-way time
    assert not m.update(9.0, -1.0)  # back in time: restart, no crash
    assert not m.update(float("nan"), -1.0) and not m.update(9.5, float("inf"))
    for t in (9.5, 10.0, 10.5):
        m.update(t, -1.0)
    assert m.update(11.0, -1.0)
    m.reset()
    assert not m.active and not m.update(11.5, -1.0)


@pytest.mark.parametrize("bad", [{"wrong_way_s": 0.0}, {"wrong_way_ratio": -0.1}, {"max_gap_s": float("nan")}])
def test_monitor_rejects_bad_settings(bad) -> None:
    kw = {"wrong_way_s": 2.0, "wrong_way_ratio": 0.25, "max_gap_s": 1.5} | bad
    with pytest.raises(ValueError, match="circulation monitor"):
        CirculationMonitor(**kw)


@pytest.mark.parametrize(("key", "value"), [("q_circ", -1.0), ("wrong_way_s", 0.0), ("wrong_way_ratio", -0.5)])
def test_params_reject_bad_circulation_settings(params, key, value) -> None:
    data = params.section_dict()
    data["nmpc"][key] = value
    with pytest.raises(ParamsError, match=key):
        params_from_mapping(data, source="test")


# ---------------------------------------------------------------- closed loop
RECOVER_WITHIN_S = 6.0  # 2 s to detect + a 180 degree turn (5.2 s at 0.6 rad/s, less when slowed)


def _with_recovery(params, q_circ: float = 2000.0):
    """The recovery as docs/guidance.md gives it (q_circ 2000, 2 s, 0.25), whatever the
    default file says."""
    return dataclasses.replace(params, nmpc=dataclasses.replace(
        params.nmpc, q_circ=q_circ, wrong_way_s=2.0, wrong_way_ratio=0.25))


def _wrong_way_loop(params, duration_s: float = 20.0):
    """Both UAVs start on a stationary orbit at phases 0 and pi, both circling clockwise:
    with the paper's cost alone this is a stable wrong-way equilibrium (they stay 180
    degrees apart, so the phase term is content, and reversing does not pay within 3 s)."""
    src = SyntheticOrbitSource(60.0)
    x0 = clockwise_states(np.zeros(2), 60.0, params.orbit.r_d_m, params.uav.v0_m_s, (0.0, math.pi))
    ms = [Nmpc(params), Nmpc(params)]
    res = run_closed_loop(ms, straight_route(0.0, duration_s), src, params, x0=x0)
    a = np.array([[_ratio_p(params, res.states[j, i]) for i in range(res.states.shape[1])] for j in range(2)])
    return res, a, ms


def _ratio_p(params, x) -> float:
    return float(circulation_ratio(x, 0.0, 0.0, 0.0, 0.0, params.orbit.r_d_m, params.uav.v0_m_s))


def test_wrong_way_uavs_are_brought_round_within_the_stated_time(params) -> None:
    p = _with_recovery(params)
    res, a, ms = _wrong_way_loop(p)
    assert np.all(a[:, 0] < -0.9)  # it did start the wrong way
    k = int(round(RECOVER_WITHIN_S / p.nmpc.ts_s))
    assert np.all(a[:, k:] > 0.25), f"still wrong-way after {RECOVER_WITHIN_S} s: {a[:, k:].min():.2f}"
    # and back on the orbit, the right way, by the end
    r = np.hypot(res.states[:, -1, 0], res.states[:, -1, 1])
    assert np.all(np.abs(r - p.orbit.r_d_m) < 8.0)
    assert all(m.counters.circulation_recoveries == 1 for m in ms)
    assert all(m.counters.circulation_ticks > 0 and not m.circulation.active for m in ms)
    assert all(s in ("ok", "suboptimal") for s in res.status[0] + res.status[1])


def test_without_the_recovery_they_keep_circling_the_wrong_way(params) -> None:
    # the paper's cost alone (q_circ = 0, the code before the recovery): the same start
    # stays clockwise for the whole run, so the test above can fail
    _, a, ms = _wrong_way_loop(_with_recovery(params, q_circ=0.0))
    assert np.all(a[:, -10:] < -0.5)
    assert all(m.counters.circulation_recoveries == 0 for m in ms)


def test_right_way_flight_never_starts_a_recovery(params) -> None:
    # converging onto a moving orbit from off the orbit, counter-clockwise
    src = SyntheticOrbitSource(70.0, offset_xy_m=(10.0, -5.0))
    x0 = initial_states(np.array([-30.0, 20.0]), 50.0, 30.0, 20.0)
    p = _with_recovery(params)
    ms = [Nmpc(p), Nmpc(p)]
    run_closed_loop(ms, straight_route(5.0, 20.0), src, p, x0=x0)
    assert all(m.counters.circulation_recoveries == 0 and m.counters.circulation_ticks == 0 for m in ms)
