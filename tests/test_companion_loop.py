"""The companion tick on a ManualClock with the real NMPC/LVFG, a fake MAVLink port and a
fake Zenoh bus at the boundary; every failure state's command is asserted."""

from __future__ import annotations

import io
import json
import math
from dataclasses import dataclass, field, replace

import numpy as np
import pytest
from pymavlink import mavutil

from companion import messages as m
from companion.adapters import make_adapter
from companion.adapters.base import quaternion_to_euler
from companion.clock import ManualClock
from companion.datatypes import OrbitLookup, VehicleState
from companion.guidance import GuidanceStatus
from companion.loop import Companion
from companion.lvfg import Lvfg
from companion.nmpc import Nmpc
from companion.supervisor import State
from companion.zenoh_link import Received
from tests._companion_peer import ORIGIN
from tests.test_adapter_ardupilot import RecordingPort

mav = mavutil.mavlink


class FakeLink(RecordingPort):
    def __init__(self, clock, autopilot="ardupilot") -> None:
        super().__init__()
        self.clock = clock
        self.autopilot = autopilot
        self.is_silent = False
        self.vs: VehicleState | None = None
        self.texts: list[str] = []
        self.values: dict[str, float] = {}
        self.counters: dict[str, int] = {}
        self.system_status = 0

    def silent(self):
        return self.is_silent

    def state(self):
        return None if self.is_silent or self.vs is None else replace(
            self.vs, stamp_s=self.clock.now())

    def statustext(self, severity, text):
        self.texts.append(text)
        return True

    def named_value_float(self, name, value):
        self.values[name] = value
        return True


@dataclass
class FakeBus:
    pair_alive: bool = True
    tracks: list = field(default_factory=list)
    plan: Received | None = None
    plans: list = field(default_factory=list)
    statuses: list = field(default_factory=list)
    zones: Received | None = None  # the GCS zone set (--gcs-no-fly)

    def take_tracks(self):
        out, self.tracks = self.tracks, []
        return out

    def pair_plan(self):
        return self.plan

    def no_fly_set(self):
        return self.zones

    def publish_plan(self, msg):
        self.plans.append(m.decode_plan(m.encode_plan(msg)))
        return True

    def publish_status(self, msg):
        self.statuses.append(m.decode_status(m.encode_status(msg)))
        return True

    def counters_copy(self):
        return {}


class Orbits:
    """Orbit centre 30 m north of the convoy at 80 m; nothing east of x_max (off the table)."""

    def __init__(self, x_max=400.0):
        self.x_max = x_max

    def lookup(self, xy):
        xy = np.asarray(xy, dtype=float)
        ok = xy[:, 0] < self.x_max
        c = xy + np.array([0.0, 30.0])
        c[~ok] = np.nan
        return OrbitLookup(c, np.where(ok, 80.0, np.nan), np.zeros(len(xy)), ok)


def track(t, x=0.0, v=5.0, seq=1):
    rec = tuple(m.TrackPoint(t - k, x - v * k, 0.0) for k in (3, 2, 1, 0))
    return m.ConvoyTrackMsg(seq=seq, stamp_s=t, recent=rec)


@pytest.fixture
def rig(params):
    clock = ManualClock(100.0)
    link = FakeLink(clock)
    link.vs = VehicleState(stamp_s=100.0, x_m=-60.0, y_m=30.0, z_m=70.0, chi_rad=0.0,
                           gamma_rad=0.0, airspeed_m_s=20.0, mode="GUIDED", armed=True)
    bus = FakeBus()
    log = io.StringIO()
    comp = Companion(
        params, uav_id="uav1", orbits=Orbits(), guidance=Nmpc(params), fallback=Lvfg(params),
        link=link, make_adapter=lambda kind: make_adapter(kind, link, params, ORIGIN),
        clock=clock, bus=bus, log_file=log,
    )
    return comp, clock, link, bus, log


def tick(comp, clock, n=1):
    d = None
    for _ in range(n):
        d = comp.tick()
        clock.advance(comp.p.companion.tick_s)
    return d


def feed(bus, clock, x=0.0, pair=True):
    bus.tracks.append(Received(track(clock.now(), x=x), clock.now()))
    if pair:  # the pair on the far side of the orbit
        bus.plan = pair_plan(clock, (x + 45.0, 30.0, 80.0))


def pair_plan(clock, xyz=(45.0, 30.0, 80.0)):
    pts = tuple(m.PlanPoint(clock.now() + 0.5 * k, *xyz) for k in range(7))
    return Received(m.PlanMsg("uav2", 1, clock.now(), pts), clock.now())


def test_engages_in_guided_and_commands_through_the_adapter(rig):
    comp, clock, link, bus, log = rig
    assert tick(comp, clock).state == State.WAITING  # no track yet: nothing sent
    assert link.calls == []
    feed(bus, clock)
    bus.plan = pair_plan(clock)
    d = tick(comp, clock)
    assert d.state == State.ENGAGED, d.text
    assert link.of("attitude") and link.of("command_int", mav.MAV_CMD_GUIDED_CHANGE_SPEED)
    assert comp.last_output.status in (GuidanceStatus.OK, GuidanceStatus.SUBOPTIMAL)
    assert bus.plans[-1].uav_id == "uav1" and len(bus.plans[-1].points) == 7
    assert bus.statuses[-1].state == "engaged"
    assert any("engaged" in t for t in link.texts)
    assert {"orb_err", "in_area", "solve_ms"} <= set(link.values)
    assert link.system_status == mav.MAV_STATE_ACTIVE
    lines = [json.loads(x) for x in log.getvalue().splitlines()]
    assert lines[-1]["state"] == "engaged" and "cmd" in lines[-1] and lines[-1]["sent"]
    assert len(lines[-1]["plan"]) == 7 and lines[-1]["convoy"] == [0.0, 0.0]
    st = bus.statuses[-1]
    assert st.orbit == (0.0, 30.0, 80.0, 45.0) and st.in_area is True  # 60 m from the centre
    assert st.leaves_area_in_horizon is not None


def test_pilot_takes_the_mode_stops_at_once(rig):
    comp, clock, link, bus, _ = rig
    feed(bus, clock)
    tick(comp, clock)
    link.vs = replace(link.vs, mode="FBWA")
    link.calls.clear()
    d = tick(comp, clock)
    assert d.state == State.RELEASED and "FBWA" in d.text
    assert link.calls == []  # not one more command
    assert comp.stream() == []
    assert bus.statuses[-1].state == "released"
    assert any("released" in t for t in link.texts)


def test_track_stale_predict_hold_hand_back_and_recover(rig, params):
    comp, clock, link, bus, _ = rig
    c = params.companion
    feed(bus, clock)
    tick(comp, clock)
    seen = []
    while clock.now() - 100.0 < c.track_hold_s + 1.0:
        link.calls.clear()
        d = tick(comp, clock)
        seen.append(d.state)
        if d.state == State.HOLDING:  # every stage gets the held orbit
            assert comp.last_output is not None and link.of("attitude")
        if d.state != State.HANDED_BACK:
            held = comp.hold_orbit
        if d.state == State.HANDED_BACK and d.hand_back:
            (rep,) = link.of("command_int", mav.MAV_CMD_DO_REPOSITION)
            assert (rep[7], rep[8]) == ORIGIN.enu_to_mavlink(
                (held.centre_x_m, held.centre_y_m, held.height_m))[:2]
    assert State.DEGRADED in seen and State.HOLDING in seen and seen[-1] == State.HANDED_BACK
    link.calls.clear()
    tick(comp, clock)
    assert link.calls == []  # handed back: silent
    feed(bus, clock, x=20.0)
    assert tick(comp, clock).state in (State.ENGAGED, State.DEGRADED)
    assert link.of("attitude")


def test_pair_missing_flies_alone(rig):
    comp, clock, link, bus, _ = rig
    feed(bus, clock)
    assert tick(comp, clock).state == State.ENGAGED
    clock.advance(3.0)  # the pair's plan is now older than pair_timeout_s
    feed(bus, clock, pair=False)
    d = tick(comp, clock)
    assert d.state == State.DEGRADED and "pair_missing" in d.reasons
    assert link.of("attitude")
    bus.pair_alive = False  # liveliness token gone: also alone
    feed(bus, clock)
    assert "pair_missing" in tick(comp, clock).reasons


def test_convoy_outside_table_holds_last_valid_orbit(rig):
    comp, clock, link, bus, _ = rig
    feed(bus, clock, x=350.0)
    tick(comp, clock)
    good = comp.last_orbit
    feed(bus, clock, x=450.0)  # off the table
    d = tick(comp, clock)
    assert d.state == State.DEGRADED and "outside_table" in d.reasons
    assert comp.last_orbit == good
    assert link.of("attitude")


def test_orbits_past_the_horizon_reach_the_nmpc_for_its_climb_preview(rig, params):
    comp, clock, _, bus, _ = rig
    seen = []
    real = comp.guidance.step
    comp.guidance.step = lambda inp, *a, **k: (seen.append(inp), real(inp, *a, **k))[1]
    feed(bus, clock)
    tick(comp, clock, 2)
    m_ahead = round(params.nmpc.climb_preview_s / params.nmpc.ts_s)
    assert m_ahead > 0 and seen, "the NMPC was not stepped"
    ahead = seen[-1].ahead
    assert ahead is not None and ahead.height_m.shape == (m_ahead,)
    assert seen[-1].orbits.height_m.shape == (params.nmpc.horizon + 1,)
    # the stages past the horizon are at the predicted convoy positions beyond it (5 m/s)
    x_last = seen[-1].orbits.centre_xy_m[-1, 0]
    np.testing.assert_allclose(np.diff(ahead.centre_xy_m[:, 0]), 2.5, atol=0.3)
    assert ahead.centre_xy_m[0, 0] == pytest.approx(x_last + 2.5, abs=0.3)
    feed(bus, clock, x=450.0)  # off the table: the last orbit is held, no preview
    tick(comp, clock)
    assert comp.ahead is None


def test_no_valid_orbit_ever_waits_and_sends_nothing(rig):
    comp, clock, link, bus, _ = rig
    comp.orbits = Orbits(x_max=-1e9)
    feed(bus, clock)
    assert tick(comp, clock).state == State.WAITING
    assert link.calls == []


class Broken:
    name = "broken"
    horizon = 6
    ts_s = 0.5
    counters = None

    def step(self, inp):
        raise RuntimeError("solver exploded")

    def reset(self):
        pass

    def not_flown(self):
        pass


def test_solver_failure_falls_back_to_lvfg_counted(rig, params):
    comp, clock, link, bus, _ = rig
    comp.guidance = Broken()
    feed(bus, clock)
    d = tick(comp, clock)
    assert d.state == State.DEGRADED and "solver_fallback" in d.reasons
    assert comp.last_output.status == GuidanceStatus.FALLBACK_LVFG
    assert comp.counters.guidance_errors == 1 and link.of("attitude")


def test_late_solver_uses_shifted_plan_then_lvfg(rig, params):
    comp, clock, _link, bus, _ = rig
    t = [0.0]

    def slow_timer():
        t[0] += 0.5  # every solve looks 0.5 s long: later than its 0.4 s deadline
        return t[0]

    feed(bus, clock)
    tick(comp, clock)  # one good plan to shift
    comp.guidance._timer = slow_timer
    statuses = []
    for _ in range(comp.guidance.horizon + 2):
        feed(bus, clock)
        tick(comp, clock)
        statuses.append(comp.last_output.status)
    assert statuses[0] == GuidanceStatus.FALLBACK_SHIFT
    assert GuidanceStatus.FALLBACK_LVFG in statuses
    assert comp.counters.guidance_status["fallback_shift"] >= 1


class Slow:
    """Wraps a law and spends 0.7 s of the injected clock in every step."""

    def __init__(self, inner, clock):
        self.inner, self.clock = inner, clock
        self.name, self.horizon, self.ts_s = inner.name, inner.horizon, inner.ts_s
        self.counters = inner.counters

    def step(self, inp):
        self.clock.advance(0.7)
        return self.inner.step(inp)

    def reset(self):
        self.inner.reset()

    def not_flown(self):
        self.inner.not_flown()


def test_overrun_is_counted_on_the_injected_clock(rig, params):
    comp, clock, _link, bus, _ = rig
    comp.guidance = Slow(Lvfg(params), clock)
    feed(bus, clock)
    tick(comp, clock)
    assert comp.counters.overruns == 1


def test_mavlink_silence_stops_commanding_and_recovers(rig):
    comp, clock, link, bus, _ = rig
    feed(bus, clock)
    tick(comp, clock)
    link.is_silent = True
    link.calls.clear()
    feed(bus, clock)
    d = tick(comp, clock)
    assert d.state == State.LINK_LOST and link.calls == [] and comp.stream() == []
    assert link.system_status == mav.MAV_STATE_CRITICAL
    link.is_silent = False
    feed(bus, clock)
    assert tick(comp, clock).state == State.ENGAGED


def test_bad_tracks_are_counted(rig):
    comp, clock, _link, bus, _ = rig
    feed(bus, clock)
    tick(comp, clock)
    bus.tracks.append(Received(track(clock.now() - 50.0), clock.now()))  # older than held
    bus.tracks.append(Received(track(clock.now() + 60.0), clock.now()))  # from the future
    tick(comp, clock)
    assert comp.counters.track_rejected == {"old": 1, "future": 1}


def test_non_finite_guidance_command_is_refused_not_sent(rig, params):
    comp, clock, link, bus, _ = rig
    lv = Lvfg(params)

    class Nan(Slow):
        def step(self, inp):
            out = self.inner.step(inp)
            cmd = replace(out.command, turn_rate_rad_s=math.nan)
            return replace(out, command=cmd)

    comp.guidance = Nan(lv, ManualClock())  # no time spent on the loop's clock
    feed(bus, clock)
    link.calls.clear()
    tick(comp, clock)
    assert comp.counters.refused == 1
    assert link.of("attitude") == [] and link.of("command_int") == []


def test_px4_primes_while_waiting_and_streams_while_engaged(params):
    clock = ManualClock(10.0)
    link = FakeLink(clock, autopilot="px4")
    link.vs = VehicleState(stamp_s=10.0, x_m=-60.0, y_m=30.0, z_m=70.0, chi_rad=0.0,
                           gamma_rad=0.0, airspeed_m_s=20.0, mode="AUTO.LOITER", armed=True)
    bus = FakeBus()
    comp = Companion(params, uav_id="uav1", orbits=Orbits(), guidance=Lvfg(params),
                     fallback=Lvfg(params), link=link,
                     make_adapter=lambda kind: make_adapter(kind, link, params, ORIGIN),
                     clock=clock, bus=bus)
    feed(bus, clock)
    assert tick(comp, clock).state == State.WAITING
    # priming, so OFFBOARD can start: the aircraft's own attitude held, not a point to fly to
    assert link.of("attitude") and not link.of("position")
    assert all(s.values.get("prime") == 1.0 for s in comp.last_sent)
    link.vs = replace(link.vs, mode="OFFBOARD")
    link.calls.clear()
    feed(bus, clock)
    assert comp.tick().state == State.ENGAGED
    for _ in range(5):
        clock.advance(0.1)
        comp.stream()
    assert len(link.of("attitude")) >= 5  # 10 Hz between solves


class Suboptimal(Slow):
    def step(self, inp):
        out = self.inner.step(inp)
        return replace(out, status=GuidanceStatus.SUBOPTIMAL)


def test_suboptimal_iterates_flown_or_replaced_by_lvfg(rig, params):
    comp, clock, link, bus, _ = rig
    comp.guidance = Suboptimal(Lvfg(params), ManualClock())
    feed(bus, clock)
    assert tick(comp, clock).state == State.ENGAGED  # accepted by default
    assert comp.last_output.status == GuidanceStatus.SUBOPTIMAL
    comp.accept_suboptimal = False
    feed(bus, clock)
    d = tick(comp, clock)
    assert comp.last_output.status == GuidanceStatus.FALLBACK_LVFG
    assert "solver_fallback" in d.reasons and link.of("attitude")
    assert comp.counters.guidance_status["suboptimal_rejected"] == 1


def test_far_from_the_orbit_lvfg_flies_the_approach(rig, params):
    comp, clock, link, bus, log = rig
    link.vs = replace(link.vs, x_m=-900.0)
    feed(bus, clock)
    tick(comp, clock)
    assert comp.approaching and comp.last_output.status == GuidanceStatus.OK
    assert json.loads(log.getvalue().splitlines()[-1])["guidance"] == "approach"
    link.vs = replace(link.vs, x_m=-45.0)  # on the orbit: the NMPC again
    feed(bus, clock)
    tick(comp, clock)
    assert not comp.approaching


def test_px4_release_stops_guidance_at_once_but_keeps_the_priming_stream(params):
    clock = ManualClock(10.0)
    link = FakeLink(clock, autopilot="px4")
    link.vs = VehicleState(stamp_s=10.0, x_m=-60.0, y_m=30.0, z_m=70.0, chi_rad=0.0,
                           gamma_rad=0.0, airspeed_m_s=20.0, mode="OFFBOARD", armed=True)
    bus = FakeBus()
    comp = Companion(params, uav_id="uav1", orbits=Orbits(), guidance=Lvfg(params),
                     fallback=Lvfg(params), link=link, expect_pair=False,
                     make_adapter=lambda kind: make_adapter(kind, link, params, ORIGIN),
                     clock=clock, bus=bus)
    feed(bus, clock)
    assert tick(comp, clock).state == State.ENGAGED
    link.vs = replace(link.vs, mode="AUTO.LOITER", x_m=-20.0)
    link.calls.clear()
    for _ in range(4):
        feed(bus, clock)
        assert tick(comp, clock).state == State.RELEASED
        for _ in range(5):
            clock.advance(0.1)
            comp.stream()
    # no guidance from the release on: only the priming stream, which holds the aircraft's
    # own (level) attitude, never a turn toward the orbit
    assert not link.of("position")
    att = link.of("attitude")
    assert att and all(abs(quaternion_to_euler(a[2])[0]) < 1e-9 for a in att)
    assert all(s.values.get("prime") == 1.0 for s in comp.last_sent)


def test_run_paces_on_the_injected_clock_and_a_clock_jump_is_not_an_overrun(rig):
    import threading

    comp, clock, link, bus, _ = rig
    start = clock.now()
    jumped = []

    def on_tick(d):
        feed(bus, clock)
        if not jumped:  # the first telemetry time arrives: the clock jumps 100 s
            jumped.append(True)
            clock.advance(100.0)

    comp.on_tick = on_tick
    comp.run(threading.Event(), max_ticks=6)
    assert comp.counters.ticks == 6
    assert comp.counters.missed_ticks == 0 and comp.counters.overruns == 0
    assert clock.now() - start == pytest.approx(100.0 + 5 * 0.5, abs=0.11)
    assert link.of("attitude")  # commanded between (stream) and at the ticks


def test_decoder_ignores_everything_before_the_autopilot_heartbeat():
    from companion.mavlink_telemetry import TelemetryDecoder

    tx = mavutil.mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    rx = mavutil.mavlink.MAVLink(None)
    dec = TelemetryDecoder(origin=ORIGIN, target_system=None, now=lambda: 0.0)
    buf = tx.attitude_encode(1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0).pack(tx)
    for msg in rx.parse_buffer(buf):
        assert dec.handle(msg) == "dropped"
    assert dec.counters == {"before_heartbeat": 1}


def test_statustext_on_every_state_change_but_not_flooded_by_flapping(rig, params):
    comp, clock, link, bus, _ = rig
    feed(bus, clock)
    tick(comp, clock)
    assert link.texts[-1].endswith("engaged")
    n = len(link.texts)
    for k in range(8):  # the pair's plan comes and goes every tick: engaged <-> degraded
        feed(bus, clock, pair=(k % 2 == 1))
        if k % 2 == 0:
            bus.plan = None
        tick(comp, clock)
    assert 1 <= len(link.texts) - n <= 3  # 4 s of flapping: at most one text per 2 s
    link.vs = replace(link.vs, mode="FBWA")
    tick(comp, clock)
    assert "released" in link.texts[-1]  # a real change is said at once


def test_restart_waits_for_a_living_pairs_first_plan_but_not_for_long(rig, params):
    """A restarted companion whose pair is alive does not engage blind to the pair's plan
    (it would plan through the pair's airspace); it waits at most pair_timeout_s."""
    comp, clock, link, bus, _ = rig
    feed(bus, clock, pair=False)  # pair alive (liveliness), no plan heard yet
    d = tick(comp, clock)
    assert d.state == State.WAITING and "waiting for its first plan" in d.text
    assert link.of("attitude") == []
    feed(bus, clock, pair=True)  # the plan arrives: engage with it
    assert tick(comp, clock).state == State.ENGAGED


def test_a_pair_that_never_plans_delays_engagement_by_pair_timeout_only(rig, params):
    comp, clock, link, bus, _ = rig
    states = []
    while clock.now() - 100.0 < params.companion.pair_timeout_s + 1.0:
        feed(bus, clock, pair=False)
        states.append(tick(comp, clock).state)
    n_wait = int(params.companion.pair_timeout_s / params.companion.tick_s)
    assert states[:n_wait] == [State.WAITING] * n_wait
    assert states[-1] == State.DEGRADED and "pair_missing" in comp.supervisor.reasons
    assert link.of("attitude")


def test_no_waiting_without_a_living_pair_or_once_commanding(rig):
    comp, clock, _link, bus, _ = rig
    bus.pair_alive = False
    feed(bus, clock, pair=False)
    d = tick(comp, clock)
    assert d.state == State.DEGRADED and "pair_missing" in d.reasons  # alone at once
    bus.pair_alive = True  # the pair comes up, without a plan yet: keep commanding
    feed(bus, clock, pair=False)
    assert tick(comp, clock).state == State.DEGRADED
