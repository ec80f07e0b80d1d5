"""ArduPlane adapter: the guided loiter point kept on the current orbit (``keep_loiter``).

At the boundary (a recording port with a scripted COMMAND_ACK source): what DO_REPOSITION
carries, when it is (re-)sent, the envelope's height clamp, 0 = off, bad orbits, refusals and
silence counted and logged (never raised), the speed re-sent after it; then the loop sending
it before the command; and one run against the real emulated ArduPlane over UDP, where the
roll override survives the reposition and, once the companion stops, the aircraft circles
the orbit and not the point where GUIDED was entered.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass

import pytest
from pymavlink import mavutil

from companion.adapters import ArduPlaneAdapter, CommandRefused
from companion.adapters.ardupilot import LOITER_ACK_TIMEOUT_S, loiter_radius_m
from companion.adapters.base import Envelope
from companion.clock import ManualClock
from companion.datatypes import GuidanceCommand, Orbit, VehicleState
from companion.frames import GeoOrigin
from companion.mavlink_link import MavlinkLink, parse_connection
from companion.params import Params, ParamsError, params_from_mapping
from tests._companion_peer import ORIGIN
from tests.test_adapter_ardupilot import RecordingPort, state
from tests.test_companion_loop import FakeBus, FakeLink, Orbits, feed, pair_plan, tick

mav = mavutil.mavlink
REPO = mav.MAV_CMD_DO_REPOSITION


@dataclass(frozen=True)
class Ack:
    result: int
    stamp_s: float


class AckPort(RecordingPort):
    """A recording port that also answers ``ack(command)`` like MavlinkLink."""

    def __init__(self) -> None:
        super().__init__()
        self.acks: dict[int, Ack] = {}

    def ack(self, command: int) -> Ack | None:
        return self.acks.get(command)

    def answer(self, command: int, result: int, stamp_s: float) -> None:
        self.acks[command] = Ack(result, stamp_s)


def _with(params: Params, **companion: float) -> Params:
    return dataclasses.replace(params, companion=dataclasses.replace(params.companion,
                                                                     **companion))


ORBIT = Orbit(120.0, -80.0, 90.0, 45.0)


def test_what_the_reposition_carries(params):
    port = AckPort()
    ad = ArduPlaneAdapter(port, params, ORIGIN)
    sent = ad.keep_loiter(ORBIT, 10.0)
    (call,) = port.of("command_int", REPO)
    _, _, frame, p1, p2, p3, p4, x, y, z = call
    lat, lon, alt_mm = ORIGIN.enu_to_mavlink((120.0, -80.0, 90.0))
    assert frame == mav.MAV_FRAME_GLOBAL and (x, y) == (lat, lon)
    assert z == pytest.approx(alt_mm / 1000) and z == pytest.approx(ORIGIN.alt_m + 90.0, abs=0.01)
    assert p2 == 0.0  # never the mode-change flag: a pilot who left GUIDED keeps his mode
    # the hold's radius at v0 (no speed sent yet), counter-clockwise
    assert p3 == pytest.approx(loiter_radius_m(45.0, Envelope(params.envelope).turn_radius_m(params.uav.v0_m_s))) and p4 < 0
    assert p1 == -1.0  # ArduPlane ignores the speed field
    assert [s.kind for s in sent] == ["guided_loiter"] and ad.loiter_counts["sent"] == 1


def test_sent_on_the_period_and_when_the_orbit_moves(params):
    port = AckPort()
    p = _with(params, guided_loiter_period_s=5.0, guided_loiter_move_m=20.0)
    ad = ArduPlaneAdapter(port, p, ORIGIN)
    ad.keep_loiter(ORBIT, 10.0)
    for t in (10.5, 12.0, 14.9):  # same orbit, within the period
        assert ad.keep_loiter(dataclasses.replace(ORBIT, centre_x_m=130.0), t) == []
    assert ad.keep_loiter(ORBIT, 15.0) != []  # the period
    assert ad.keep_loiter(dataclasses.replace(ORBIT, centre_y_m=-59.0), 15.5) != []  # 21 m
    assert ad.keep_loiter(dataclasses.replace(ORBIT, centre_y_m=-45.0), 16.0) == []  # 14 m


def test_a_faster_speed_re_sends_it_at_once_with_a_wider_radius(params):
    """A dead companion must leave a circle ArduPlane can fly at the speed it keeps: a speed
    that needs a wider radius (more than 1 m) re-sends the point within the period, a slower
    one waits for the period."""
    port = AckPort()
    ad = ArduPlaneAdapter(port, params, ORIGIN)
    ad.engage(state(), 9.0)
    ad.aim_loiter(ORBIT)

    def radii(v: float, t: float) -> list[float]:
        port.calls.clear()
        ad.command(GuidanceCommand(v, 0.0, 0.0, 0.0), state(), t)
        return [c[5] for c in port.of("command_int", REPO)]

    assert radii(20.0, 10.0) == [pytest.approx(1.2 * 34.23, abs=0.01)]  # 1.2 x the 50 deg turn
    assert radii(20.2, 10.5) == []  # 0.7 m wider: not worth a message
    assert radii(24.0, 11.0) == [pytest.approx(1.2 * 49.29, abs=0.01)]
    assert radii(18.0, 11.5) == []  # narrower: on the period
    assert radii(18.0, 16.0) == [pytest.approx(loiter_radius_m(45.0, Envelope(params.envelope).turn_radius_m(18.0)))]
    assert radii(50.0, 16.5) == [pytest.approx(loiter_radius_m(45.0, Envelope(params.envelope).turn_radius_m(30.0)))]  # clamped


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), None])
def test_a_missing_or_non_finite_speed_falls_back_to_the_kept_one(params, bad):
    """keep_loiter without a usable speed sizes the circle for the speed last sent (ArduPlane
    flies it), else v0: never a NaN radius on the wire."""
    env = Envelope(params.envelope)
    port = AckPort()
    ad = ArduPlaneAdapter(port, params, ORIGIN)
    ad.keep_loiter(ORBIT, 10.0, bad)
    (call,) = port.of("command_int", REPO)
    assert call[5] == pytest.approx(loiter_radius_m(45.0, env.turn_radius_m(params.uav.v0_m_s)))
    ad.engage(state(), 11.0)
    ad.command(GuidanceCommand(26.0, 0.0, 0.0, 0.0), state(), 11.0)  # sends 26 m/s
    port.calls.clear()
    ad.keep_loiter(ORBIT, 20.0, bad)  # the period has run out: re-sent
    (call,) = port.of("command_int", REPO)
    assert call[5] == pytest.approx(loiter_radius_m(45.0, env.turn_radius_m(26.0)))


def test_height_change_triggers_and_move_zero_is_period_only(params):
    port = AckPort()
    ad = ArduPlaneAdapter(port, _with(params, guided_loiter_move_m=20.0), ORIGIN)
    ad.keep_loiter(ORBIT, 10.0)
    assert ad.keep_loiter(dataclasses.replace(ORBIT, height_m=115.0), 10.5) != []
    port2 = AckPort()
    ad2 = ArduPlaneAdapter(port2, _with(params, guided_loiter_move_m=0.0), ORIGIN)
    ad2.keep_loiter(ORBIT, 10.0)
    assert ad2.keep_loiter(dataclasses.replace(ORBIT, centre_x_m=900.0), 11.0) == []
    assert ad2.keep_loiter(dataclasses.replace(ORBIT, centre_x_m=900.0), 15.0) != []


def test_period_zero_turns_it_off(params):
    port = AckPort()
    ad = ArduPlaneAdapter(port, _with(params, guided_loiter_period_s=0.0), ORIGIN)
    for t in (10.0, 20.0, 30.0):
        assert ad.keep_loiter(dataclasses.replace(ORBIT, centre_x_m=t * 100), t) == []
    assert port.calls == []


def test_height_clamped_to_the_orbit_bounds(params):
    port = AckPort()
    ad = ArduPlaneAdapter(port, params, ORIGIN)
    sent = ad.keep_loiter(dataclasses.replace(ORBIT, height_m=900.0), 10.0)
    assert port.of("command_int", REPO)[-1][9] == pytest.approx(params.orbit.h_max_m, abs=0.01)
    assert sent[0].clamped == ("height",)
    ad.engage(state(), 11.0)  # a new engagement sends at once
    ad.keep_loiter(dataclasses.replace(ORBIT, height_m=-40.0), 11.0)
    assert port.of("command_int", REPO)[-1][9] == pytest.approx(params.orbit.h_min_m, abs=0.01)
    assert ad.envelope.clamp_counts["height"] == 2


@pytest.mark.parametrize("bad", [
    Orbit(math.nan, 0.0, 90.0, 45.0), Orbit(0.0, math.inf, 90.0, 45.0),
    Orbit(0.0, 0.0, math.nan, 45.0), Orbit(2e6, 0.0, 90.0, 45.0),
    Orbit(0.0, 0.0, 90.0, math.nan)])
def test_a_bad_orbit_sends_nothing_and_is_counted(params, bad, caplog):
    port = AckPort()
    ad = ArduPlaneAdapter(port, params, ORIGIN)
    with caplog.at_level(logging.WARNING):
        assert ad.keep_loiter(bad, 10.0) == []
        assert ad.keep_loiter(bad, 20.0) == []
    assert port.calls == [] and ad.loiter_counts["invalid"] == 2
    assert sum("guided loiter point not sent" in r.message for r in caplog.records) == 1
    assert ad.keep_loiter(ORBIT, math.nan) == [] and ad.loiter_counts["invalid"] == 3


def test_acks_accepted_refused_and_missing_are_counted_never_raised(params, caplog):
    port = AckPort()
    ad = ArduPlaneAdapter(port, _with(params, guided_loiter_period_s=1.0), ORIGIN)
    ad.keep_loiter(ORBIT, 10.0)
    port.answer(REPO, mav.MAV_RESULT_ACCEPTED, 10.1)
    ad.keep_loiter(ORBIT, 10.5)  # checks the ACK; not due yet
    assert ad.loiter_counts == {"sent": 1, "accepted": 1, "refused": 0, "no_ack": 0,
                                "invalid": 0}
    ad.keep_loiter(ORBIT, 11.0)  # sent again
    port.answer(REPO, mav.MAV_RESULT_DENIED, 11.1)  # e.g. outside the fence
    with caplog.at_level(logging.WARNING):
        ad.keep_loiter(ORBIT, 11.5)
        assert ad.loiter_counts["refused"] == 1
        ad.keep_loiter(ORBIT, 12.0)  # sent again; ArduPlane then says nothing
        ad.keep_loiter(ORBIT, 12.0 + LOITER_ACK_TIMEOUT_S - 0.1)
        assert ad.loiter_counts["no_ack"] == 0
        ad.keep_loiter(ORBIT, 12.0 + LOITER_ACK_TIMEOUT_S + 0.1)
    assert ad.loiter_counts["no_ack"] == 1
    msgs = [r.message for r in caplog.records]
    assert any("refused the guided loiter point" in m and "result 2" in m for m in msgs)
    assert any("no COMMAND_ACK for the guided loiter point" in m for m in msgs)
    ad.keep_loiter(ORBIT, 30.0)
    port.answer(REPO, mav.MAV_RESULT_FAILED, 30.1)  # not in GUIDED any more
    ad.keep_loiter(ORBIT, 30.2)
    assert ad.loiter_counts["refused"] == 2


def test_a_port_without_acks_still_sends(params):
    port = RecordingPort()
    ad = ArduPlaneAdapter(port, params, ORIGIN)
    ad.keep_loiter(ORBIT, 10.0)
    ad.keep_loiter(ORBIT, 100.0)
    assert len(port.of("command_int", REPO)) == 2 and ad.loiter_counts["no_ack"] == 0


def test_speed_is_re_sent_after_a_reposition_and_release_stops_it(params):
    port = AckPort()
    ad = ArduPlaneAdapter(port, params, ORIGIN)
    cmd = GuidanceCommand(22.0, 0.0, 0.0, 0.0)
    ad.engage(state(), 10.0)
    ad.command(cmd, state(), 10.0)
    ad.command(cmd, state(), 10.5)
    assert len(port.of("command_int", mav.MAV_CMD_GUIDED_CHANGE_SPEED)) == 1
    ad.keep_loiter(ORBIT, 11.0)
    ad.command(cmd, state(), 11.0)
    assert len(port.of("command_int", mav.MAV_CMD_GUIDED_CHANGE_SPEED)) == 2
    ad.release()
    ad.keep_loiter(ORBIT, 11.5)  # (the loop calls it only while commanding) re-armed: sends
    assert len(port.of("command_int", REPO)) == 2


def test_the_command_sends_the_aimed_point_first_and_a_refused_one_nothing(params):
    port = AckPort()
    ad = ArduPlaneAdapter(port, params, ORIGIN, turn="heading")
    ad.engage(state(), 10.0)
    ad.aim_loiter(ORBIT)
    with pytest.raises(CommandRefused):
        ad.command(GuidanceCommand(20.0, math.nan, 0.0, 0.0), state(), 10.0)
    assert port.calls == []  # nothing at all on a refused tick
    sent = ad.command(GuidanceCommand(20.0, 0.2, 0.0, 0.0), state(), 10.0)
    kinds = [c[1] for c in port.of("command_int")]
    # the reposition cancels CHANGE_HEADING in ArduPlane: the heading follows it
    assert kinds[0] == REPO and mav.MAV_CMD_GUIDED_CHANGE_HEADING in kinds[1:]
    assert sent[0].kind == "guided_loiter"
    port.calls.clear()
    ad.command(GuidanceCommand(20.0, 0.2, 0.0, 0.0), state(), 10.5)
    assert port.of("command_int", REPO) == []  # not due
    ad.aim_loiter(None)
    ad.command(GuidanceCommand(20.0, 0.2, 0.0, 0.0), state(), 20.0)
    assert port.of("command_int", REPO) == []


def test_the_loop_aims_it_at_the_current_orbit_and_counts(params):
    from companion.adapters import make_adapter
    from companion.loop import Companion
    from companion.lvfg import Lvfg

    clock = ManualClock(100.0)
    link, bus = FakeLink(clock), FakeBus()
    link.vs = VehicleState(stamp_s=100.0, x_m=-60.0, y_m=30.0, z_m=70.0, chi_rad=0.0,
                           gamma_rad=0.0, airspeed_m_s=20.0, mode="GUIDED", armed=True)
    comp = Companion(params, uav_id="uav1", orbits=Orbits(), guidance=Lvfg(params),
                     fallback=Lvfg(params), link=link, clock=clock, bus=bus,
                     make_adapter=lambda kind: make_adapter(kind, link, params, ORIGIN))
    feed(bus, clock)
    bus.plan = pair_plan(clock)
    tick(comp, clock)
    calls = [c for c in link.calls if c[0] == "command_int"]
    assert calls and calls[0][1] == REPO and calls[0][4] == 0.0  # first, no mode change
    lat, lon, _ = ORIGIN.enu_to_mavlink((0.0, 30.0, 80.0))  # Orbits(): 30 m north, 80 m
    assert (calls[0][7], calls[0][8]) == (lat, lon)
    tick(comp, clock)
    assert comp.counters.flat()["loiter_sent"] == 1


def test_params_reject_negative_values(params):
    base = {s: dataclasses.asdict(getattr(params, s)) for s in (
        "mission", "feasible", "orbit", "tables", "uav", "nmpc", "envelope", "companion")}
    for key in ("guided_loiter_period_s", "guided_loiter_move_m"):
        bad = {**base, "companion": {**base["companion"], key: -1.0}}
        with pytest.raises(ParamsError, match=key):
            params_from_mapping(bad)
    missing = {**base, "companion": {k: v for k, v in base["companion"].items()
                                     if k != "guided_loiter_period_s"}}
    with pytest.raises(ParamsError, match="missing key 'guided_loiter_period_s'"):
        params_from_mapping(missing)


# --- against the real emulated ArduPlane over UDP ---------------------------------------------
def test_against_the_emulator_override_survives_then_it_circles_the_orbit(params):
    from sim.autopilot.core import VehicleConfig
    from sim.world import World

    cfg = VehicleConfig(udp_port=0, tcp_port=-1, boot_delay_s=0.0, start="air")
    with World([cfg], speedup=None) as w:
        veh = w.vehicles[0].vehicle
        home = GeoOrigin(*veh.latlon_of(0.0, 0.0), veh.home_alt_amsl_m)
        clock = ManualClock(0.0)
        with MavlinkLink(parse_connection(f"udpout:127.0.0.1:{w.vehicles[0].udp_port}"),
                         clock=clock, origin=home, silence_clock=clock) as link:

            def run(sim_s: float) -> None:
                end = w.t_s + sim_s
                while w.t_s < end:
                    w.step()
                    link.pump(blocking_s=0.0)
                    clock.advance(max(w.t_s - clock.now(), 0.0))
                    link.keepalive()

            link.keepalive()
            run(2.0)
            st = link.state()
            assert st is not None and st.mode == "GUIDED"
            ad = ArduPlaneAdapter(link, params, home)
            ad.engage(st, clock.now())
            orbit = Orbit(400.0, 300.0, 110.0, 45.0)  # 500 m from where GUIDED was entered
            rolls = []
            for _ in range(14):  # 7 s commanding a 31 deg left bank, the point re-aimed
                st = link.state()
                assert st is not None
                ad.keep_loiter(orbit, clock.now())
                ad.command(GuidanceCommand(20.0, 0.3, 0.0, 0.0), st, clock.now())
                run(0.5)
                rolls.append(math.degrees(link.state().bank_rad))
            assert ad.loiter_counts["sent"] >= 1 and ad.loiter_counts["accepted"] >= 1
            assert ad.loiter_counts["refused"] == 0
            # the roll override survived the reposition: still banked as commanded, not
            # turning for the new point (which lies ahead-right)
            assert all(r < -20.0 for r in rolls[7:]), rolls
            # the companion dies: nothing more is sent. After GUIDED_TIMEOUT ArduPlane flies
            # to the loiter point and circles it
            run(70.0)
            d = []
            for _ in range(40):
                run(0.5)
                st = link.state()
                assert st is not None and st.mode == "GUIDED"
                d.append(math.hypot(st.x_m - orbit.centre_x_m, st.y_m - orbit.centre_y_m))
            mean = sum(d) / len(d)
            assert 20.0 < mean < 60.0, d  # r_d - 16 m commanded (+ the L1 law's few m)
            assert abs(link.state().z_m - orbit.height_m) < 15.0
