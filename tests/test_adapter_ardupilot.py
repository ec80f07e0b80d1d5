"""ArduPlane GUIDED adapter: what goes on the wire, the envelope clamp, hold, release, and
the bank slew after (re-)engagement (the first commands continue from the measured bank)."""

from __future__ import annotations

import dataclasses
import itertools
import math

import pytest
from pymavlink import mavutil

from companion.adapters import ArduPlaneAdapter, CommandRefused, make_adapter
from companion.adapters.ardupilot import LOITER_TURN_FACTOR, loiter_radius_m
from companion.adapters.base import BankSlew, Envelope, quaternion_to_euler
from companion.clock import ManualClock
from companion.datatypes import GuidanceCommand, Orbit, VehicleState
from companion.mavlink_link import MavlinkLink, parse_connection
from companion.params import ParamsError, params_from_mapping
from tests._companion_peer import ORIGIN, ScriptedAutopilot, free_udp_port

mav = mavutil.mavlink


class RecordingPort:
    def __init__(self) -> None:
        self.calls: list[tuple] = []

    def command_int(self, command, frame, p1=0.0, p2=0.0, p3=0.0, p4=0.0, x=0, y=0, z=0.0):
        self.calls.append(("command_int", command, frame, p1, p2, p3, p4, x, y, z))
        return True

    def command_long(self, command, *params):
        self.calls.append(("command_long", command, *params))
        return True

    def set_attitude_target(self, type_mask, q, thrust=0.0):
        self.calls.append(("attitude", type_mask, q, thrust))
        return True

    def set_position_target_global_int(self, type_mask, lat_e7, lon_e7, alt_m, vel_ned):
        self.calls.append(("position", type_mask, lat_e7, lon_e7, alt_m, vel_ned))
        return True

    def of(self, kind, command=None):
        return [c for c in self.calls if c[0] == kind and (command is None or c[1] == command)]


def state(**kw) -> VehicleState:
    base = dict(stamp_s=10.0, x_m=0.0, y_m=0.0, z_m=80.0, chi_rad=0.0, gamma_rad=0.0,
                airspeed_m_s=20.0, mode="GUIDED", armed=True)
    base.update(kw)
    return VehicleState(**base)


def test_roll_override_speed_and_reachable_altitude(params):
    port = RecordingPort()
    ad = ArduPlaneAdapter(port, params, ORIGIN)
    w = 0.3
    bank = -math.atan(20.0 * w / 9.80665)  # already banked as commanded: no slew
    ad.command(GuidanceCommand(22.0, w, 0.0, 2.0), state(turn_rate_rad_s=w, bank_rad=bank), 10.0)
    (spd,) = port.of("command_int", mav.MAV_CMD_GUIDED_CHANGE_SPEED)
    assert spd[3] == mav.SPEED_TYPE_AIRSPEED and spd[4] == 22.0 and spd[5] == 0.0
    (att,) = port.of("attitude")
    assert att[1] == 198  # roll only: TECS keeps pitch and throttle
    roll, pitch, yaw = quaternion_to_euler(att[2])
    assert roll == pytest.approx(bank, abs=1e-6)  # CCW: left wing down (roll = -atan(v w / g))
    assert pitch == pytest.approx(0.0) and yaw == pytest.approx(0.0)  # q's yaw goes to rudder
    (alt,) = port.of("command_int", mav.MAV_CMD_GUIDED_CHANGE_ALTITUDE)
    assert alt[2] == mav.MAV_FRAME_GLOBAL and alt[5] == 0.0  # AMSL, no rate (issue 33846)
    assert alt[9] == pytest.approx(ORIGIN.alt_m + 80.0 + 2.0 * ad.altitude_lead_s)


def test_speed_not_resent_unless_changed_or_refresh_due(params):
    port = RecordingPort()
    ad = ArduPlaneAdapter(port, params, ORIGIN, refresh_s=2.0)
    cmd = GuidanceCommand(20.0, 0.0, 0.0, 0.0)
    for t in (10.0, 10.5, 11.0):
        ad.command(cmd, state(), t)
    assert len(port.of("command_int", mav.MAV_CMD_GUIDED_CHANGE_SPEED)) == 1
    ad.command(GuidanceCommand(21.0, 0.0, 0.0, 0.0), state(), 11.5)
    ad.command(GuidanceCommand(21.0, 0.0, 0.0, 0.0), state(), 13.6)  # refresh
    assert len(port.of("command_int", mav.MAV_CMD_GUIDED_CHANGE_SPEED)) == 3
    ad.engage(state(), 14.0)  # a mode change resets ArduPlane's targets: send again
    ad.command(GuidanceCommand(21.0, 0.0, 0.0, 0.0), state(), 14.0)
    assert len(port.of("command_int", mav.MAV_CMD_GUIDED_CHANGE_SPEED)) == 4


def test_envelope_clamps_everything_sent(params):
    env = params.envelope
    port = RecordingPort()
    ad = ArduPlaneAdapter(port, params, ORIGIN)
    lim = math.radians(env.bank_max_deg)
    ad.command(GuidanceCommand(99.0, 5.0, 0.0, 40.0), state(bank_rad=-lim), 10.0)
    assert port.of("command_int", mav.MAV_CMD_GUIDED_CHANGE_SPEED)[0][4] == env.airspeed_max_m_s
    roll = quaternion_to_euler(port.of("attitude")[0][2])[0]
    assert roll == pytest.approx(-math.radians(env.bank_max_deg))
    alt = port.of("command_int", mav.MAV_CMD_GUIDED_CHANGE_ALTITUDE)[0][9]
    assert alt - 80.0 == pytest.approx(env.climb_max_m_s * ad.altitude_lead_s)
    port.calls.clear()
    ad.engage(state(bank_rad=lim), 11.0)  # banked the other way when (re-)engaged
    ad.command(GuidanceCommand(1.0, -5.0, 0.0, -40.0), state(bank_rad=lim), 11.0)
    assert port.of("command_int", mav.MAV_CMD_GUIDED_CHANGE_SPEED)[0][4] == env.airspeed_min_m_s
    assert quaternion_to_euler(port.of("attitude")[0][2])[0] == pytest.approx(
        math.radians(env.bank_max_deg))
    alt = port.of("command_int", mav.MAV_CMD_GUIDED_CHANGE_ALTITUDE)[0][9]
    assert alt - 80.0 == pytest.approx(-env.sink_max_m_s * ad.altitude_lead_s)
    assert ad.envelope.clamp_counts["airspeed"] == 2


@pytest.mark.parametrize("field", ["airspeed_m_s", "turn_rate_rad_s", "climb_rate_m_s"])
def test_non_finite_command_sends_nothing(params, field):
    port = RecordingPort()
    ad = ArduPlaneAdapter(port, params, ORIGIN)
    vals = dict(airspeed_m_s=20.0, turn_rate_rad_s=0.1, path_angle_rate_rad_s=0.0,
                climb_rate_m_s=0.0)
    vals[field] = float("nan")
    with pytest.raises(CommandRefused):
        ad.command(GuidanceCommand(**vals), state(), 10.0)
    assert port.calls == [] and ad.refused == 1
    assert ad.stream(state(), 12.0) == []  # and nothing is kept alive


def test_turn_rate_loop_closes_on_measured_course_rate(params):
    port = RecordingPort()
    ad = ArduPlaneAdapter(port, params, ORIGIN)
    w = 0.3
    bank = -math.atan(20.0 * w / 9.80665)  # banked as commanded (no slew), yet turning slower
    for k in range(8):  # the plane turns at 0.75 of what the bank should give (measured)
        ad.command(GuidanceCommand(20.0, w, 0.0, 0.0),
                   state(turn_rate_rad_s=0.75 * w, bank_rad=bank), 10.0 + 0.5 * k)
    rolls = [quaternion_to_euler(c[2])[0] for c in port.of("attitude")]
    assert rolls[-1] < rolls[0] - math.radians(3)  # banks harder (left) to reach the rate


def test_heading_option_and_pitch_option(params):
    port = RecordingPort()
    ad = ArduPlaneAdapter(port, params, ORIGIN, turn="heading", climb="pitch")
    bank = -math.atan(20.0 * 0.2 / 9.80665)
    ad.command(GuidanceCommand(20.0, 0.2, 0.0, 2.0), state(chi_rad=0.0, bank_rad=bank), 10.0)
    (hdg,) = port.of("command_int", mav.MAV_CMD_GUIDED_CHANGE_HEADING)
    assert hdg[3] == 0.0  # course over ground
    assert hdg[4] == pytest.approx((90.0 - math.degrees(0.2 * ad.lookahead_s)) % 360.0, abs=1e-6)
    assert hdg[5] == pytest.approx(20.0 * 0.2, rel=1e-6)  # lateral accel v w -> bank atan(a/g)
    (att,) = port.of("attitude")
    assert att[1] == 197  # pitch only, the heading controller keeps roll
    assert quaternion_to_euler(att[2])[1] == pytest.approx(math.asin(2.0 / 20.0) + 0.03)
    assert not port.of("command_int", mav.MAV_CMD_GUIDED_CHANGE_ALTITUDE)
    with pytest.raises(ValueError, match="turn method"):
        ArduPlaneAdapter(port, params, ORIGIN, turn="yaw")


def test_stream_keeps_override_alive_and_release_stops_it(params):
    port = RecordingPort()
    ad = ArduPlaneAdapter(port, params, ORIGIN)
    ad.command(GuidanceCommand(20.0, 0.2, 0.0, 0.0), state(), 10.0)
    assert ad.stream(state(), 10.5) == []  # sent 0.5 s ago
    assert len(ad.stream(state(), 11.2)) == 1
    ad.release()
    assert ad.stream(state(), 13.0) == []


def test_hold_repositions_at_the_orbit_centre(params):
    port = RecordingPort()
    ad = ArduPlaneAdapter(port, params, ORIGIN)
    ad.command(GuidanceCommand(20.0, 0.2, 0.0, 0.0), state(), 10.0)
    port.calls.clear()
    ad.hold(Orbit(150.0, -60.0, 90.0, 45.0), state(), 11.0)
    (rep,) = port.of("command_int", mav.MAV_CMD_DO_REPOSITION)
    lat, lon, alt_mm = ORIGIN.enu_to_mavlink((150.0, -60.0, 90.0))
    assert (rep[7], rep[8]) == (lat, lon) and rep[9] == pytest.approx(alt_mm / 1000)
    # r_d - 16 = 29 m would need a 54.5 deg bank at the 20 m/s it keeps: 1.2 x the 50 deg
    # turn's radius (45 deg: bank left to correct with)
    turn_20 = 20.0 ** 2 / (9.80665 * math.tan(math.radians(params.envelope.bank_max_deg)))
    assert rep[4] == mav.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE
    assert rep[5] == pytest.approx(LOITER_TURN_FACTOR * turn_20) and turn_20 > 45.0 - 16.0
    assert ad.stream(state(), 14.0) == []  # nothing more after handing back
    with pytest.raises(CommandRefused):
        ad.hold(Orbit(float("nan"), 0.0, 90.0, 45.0), state(), 12.0)


@pytest.mark.parametrize(("speed", "radius"), [(14.0, 45.0 - 16.0), (20.0, 1.2 * 34.23),
                                               (24.0, 1.2 * 49.29), (None, 1.2 * 34.23)])
def test_the_hold_radius_follows_the_speed_it_keeps(params, speed, radius):
    """ArduPlane keeps the last speed sent in its loiter (None: none sent since engaging, so
    v0, 20 m/s); the radius is the orbit's less 16 m but never below 1.2 x the 50 deg turn."""
    port = RecordingPort()
    ad = ArduPlaneAdapter(port, params, ORIGIN)
    if speed is not None:
        ad.command(GuidanceCommand(speed, 0.0, 0.0, 0.0), state(), 10.0)
    ad.release()  # the speed survives a release: ArduPlane still flies it
    ad.hold(Orbit(150.0, -60.0, 90.0, 45.0), state(), 11.0)
    (rep,) = port.of("command_int", mav.MAV_CMD_DO_REPOSITION)
    assert rep[5] == pytest.approx(radius, abs=0.01)
    assert loiter_radius_m(20.0, 10.0) == 20.0  # never below 20 m
    assert loiter_radius_m(45.0, 12.0) == 29.0
    assert loiter_radius_m(45.0, 41.0) == pytest.approx(LOITER_TURN_FACTOR * 41.0)
    env = Envelope(params.envelope)  # 50 deg, 12-30 m/s
    assert env.turn_radius_m(24.0) == pytest.approx(576 / (9.80665 * math.tan(math.radians(50))))
    assert env.turn_radius_m(60.0) == env.turn_radius_m(30.0)  # the envelope's airspeeds
    assert env.turn_radius_m(float("-inf")) == env.turn_radius_m(12.0)


def test_over_real_udp_the_autopilot_sees_the_right_messages(params):
    port = free_udp_port()
    clock = ManualClock(10.0)
    with ScriptedAutopilot(port) as peer, MavlinkLink(
        parse_connection(f"udpout:127.0.0.1:{port}"), clock=clock, origin=ORIGIN,
        silence_clock=clock,
    ) as link:
        peer.wait_connected()
        for _ in range(30):
            peer.send_telemetry()
            link.pump(blocking_s=0.02)
            if link.state() is not None:
                break
        ad = make_adapter(link.autopilot, link, params, ORIGIN)
        ad.engage(link.state(), clock.now())
        ad.command(GuidanceCommand(21.0, 0.25, 0.0, 1.0), link.state(), clock.now())
        peer.poll(0.4)
        att = peer.of_type("SET_ATTITUDE_TARGET")
        assert att and att[0].type_mask == 198 and att[0].target_system == 1
        roll = quaternion_to_euler(tuple(att[0].q))[0]
        # engaged: the first roll is one slew step from the measured bank towards -atan(v w / g)
        measured = link.state().bank_rad
        target = -math.atan(20.0 * 0.25 / 9.80665)
        step = math.radians(params.companion.engage_bank_rate_deg_s) * params.companion.tick_s
        assert measured - target > step  # (so the slew shows)
        assert roll == pytest.approx(measured - step, abs=1e-5)
        cmds = {c.command: c for c in peer.of_type("COMMAND_INT")}
        assert cmds[mav.MAV_CMD_GUIDED_CHANGE_SPEED].param2 == pytest.approx(21.0)
        assert cmds[mav.MAV_CMD_GUIDED_CHANGE_ALTITUDE].frame == mav.MAV_FRAME_GLOBAL
        for _ in range(10):
            link.pump(blocking_s=0.02)
        ack = link.ack(mav.MAV_CMD_GUIDED_CHANGE_SPEED)
        assert ack is not None and ack.result == mav.MAV_RESULT_ACCEPTED


def test_climb_comes_from_the_plans_horizon(params):
    port = RecordingPort()
    ad = ArduPlaneAdapter(port, params, ORIGIN)
    plan = tuple((10.0 + 0.5 * k, 0.0, 0.0, 80.0 - 1.0 * k) for k in range(7))  # -2 m/s
    ad.command(GuidanceCommand(20.0, 0.0, 0.0, 0.0), state(), 10.0, plan)
    alt = port.of("command_int", mav.MAV_CMD_GUIDED_CHANGE_ALTITUDE)[0][9]
    assert alt - 80.0 == pytest.approx(-2.0 * ad.altitude_lead_s)


# --- the bank slew after (re-)engagement -------------------------------------------------------
def _rolls(port: RecordingPort) -> list[float]:
    return [quaternion_to_euler(c[2])[0] for c in port.of("attitude")]


def _step(params) -> float:
    return math.radians(params.companion.engage_bank_rate_deg_s) * params.companion.tick_s


def test_first_commands_slew_from_the_measured_bank_then_pass_unchanged(params):
    port = RecordingPort()
    ad = ArduPlaneAdapter(port, params, ORIGIN)
    step, tick = _step(params), params.companion.tick_s
    measured = math.radians(-30.0)  # a restarted companion finds the plane banked left
    target = -math.radians(params.envelope.bank_max_deg)  # what LVFG asks at once
    ad.command(GuidanceCommand(20.0, 5.0, 0.0, 0.0), state(bank_rad=measured), 9.5)
    assert _rolls(port) == [pytest.approx(target)]  # not engaged (the loop always engages)
    port.calls.clear()
    ad.engage(state(bank_rad=measured), 10.0)
    sent = []
    for k in range(4):  # the measured bank lags (the aircraft follows): only the first counts
        sent += ad.command(GuidanceCommand(20.0, 5.0, 0.0, 0.0),
                           state(bank_rad=measured + 0.3 * k), 10.0 + tick * k)
    r = _rolls(port)
    assert r[0] == pytest.approx(measured - step)  # one step from where the aircraft is
    assert r[1] == pytest.approx(target)  # 50 - 40 = 10 deg = one step: reached
    assert "bank_slew" in sent[1].clamped and "bank_slew" not in sent[-1].clamped
    # slewing is over: a later command far away is sent as it is (no lag in normal flight)
    ad.command(GuidanceCommand(20.0, -5.0, 0.0, 0.0), state(bank_rad=target), 12.0)
    assert _rolls(port)[-1] == pytest.approx(-target)


def test_every_step_while_slewing_is_bounded_by_rate_times_dt(params):
    port = RecordingPort()
    ad = ArduPlaneAdapter(port, params, ORIGIN)
    rate = math.radians(params.companion.engage_bank_rate_deg_s)
    times = [10.0, 10.1, 10.35, 10.85, 14.0, 13.0, 13.5]  # irregular, a late one, a step back
    ad.engage(state(), 10.0)
    for t in times:
        ad.command(GuidanceCommand(20.0, -5.0, 0.0, 0.0), state(bank_rad=0.0), t)
    r = [0.0, *_rolls(port)]
    dts = [params.companion.tick_s, *(b - a for a, b in itertools.pairwise(times))]
    for k, dt in enumerate(dts):  # dt capped at one tick, never negative
        bound = rate * min(max(dt, 0.0), params.companion.tick_s)
        assert abs(r[k + 1] - r[k]) <= bound + 1e-9, (k, r)
    assert r[-1] > r[1] > 0.0  # right turn, growing towards the limit
    assert r[-1] <= math.radians(params.envelope.bank_max_deg)


def test_every_engagement_restarts_the_slew(params):
    port = RecordingPort()
    ad = ArduPlaneAdapter(port, params, ORIGIN)
    step = _step(params)
    lvl = state(bank_rad=0.0)
    ad.engage(lvl, 10.0)
    ad.command(GuidanceCommand(20.0, 5.0, 0.0, 0.0), lvl, 10.0)
    ad.command(GuidanceCommand(20.0, 5.0, 0.0, 0.0), lvl, 10.5)
    ad.command(GuidanceCommand(20.0, 5.0, 0.0, 0.0), lvl, 11.0)
    ad.command(GuidanceCommand(20.0, 5.0, 0.0, 0.0), lvl, 11.5)
    ad.command(GuidanceCommand(20.0, 5.0, 0.0, 0.0), lvl, 12.0)
    assert _rolls(port)[-1] == pytest.approx(-math.radians(params.envelope.bank_max_deg))
    for leave in (ad.release, lambda: ad.hold(Orbit(0.0, 0.0, 90.0, 45.0), lvl, 12.0), None):
        if leave is not None:
            leave()
        ad.engage(state(bank_rad=math.radians(10.0)), 13.0)
        ad.command(GuidanceCommand(20.0, 5.0, 0.0, 0.0), state(bank_rad=math.radians(10.0)), 13.0)
        assert _rolls(port)[-1] == pytest.approx(math.radians(10.0) - step)


def test_measured_bank_beyond_the_envelope_or_not_finite(params):
    lim = math.radians(params.envelope.bank_max_deg)
    step = _step(params)
    port = RecordingPort()
    ad = ArduPlaneAdapter(port, params, ORIGIN)  # measured 70 deg right, target hard left
    ad.engage(state(bank_rad=math.radians(70.0)), 10.0)
    sent = ad.command(GuidanceCommand(20.0, 5.0, 0.0, 0.0),
                      state(bank_rad=math.radians(70.0)), 10.0)
    assert _rolls(port)[-1] == pytest.approx(lim)  # 70 - 10 = 60 deg: the envelope still wins
    assert {"bank", "bank_slew"} <= set(sent[-1].clamped)
    for bad in (math.nan, math.inf):  # an unknown bank is taken as level
        ad.engage(state(), 11.0)
        ad.command(GuidanceCommand(20.0, 5.0, 0.0, 0.0), state(bank_rad=bad), 11.0)
        assert _rolls(port)[-1] == pytest.approx(-step)


def test_no_course_rate_wind_up_while_slewing(params):
    port = RecordingPort()
    ad = ArduPlaneAdapter(port, params, ORIGIN)
    w, tick = 0.3, params.companion.tick_s
    target = -math.atan(20.0 * w / 9.80665)  # 31.5 deg left: four steps from level
    ad.engage(state(), 10.0)
    for k in range(6):  # the plane never turns at all while the bank is slewed
        ad.command(GuidanceCommand(20.0, w, 0.0, 0.0), state(turn_rate_rad_s=0.0), 10.0 + tick * k)
    r = _rolls(port)
    assert r[3] == pytest.approx(target)  # reached with no integral behind it...
    assert r[4] < r[3]  # ...which only then starts to bank harder for the missing rate


def test_heading_option_slews_the_turn_too(params):
    port = RecordingPort()
    ad = ArduPlaneAdapter(port, params, ORIGIN, turn="heading")
    ad.engage(state(), 10.0)
    ad.command(GuidanceCommand(20.0, 0.5, 0.0, 0.0), state(chi_rad=0.0, bank_rad=0.0), 10.0)
    (hdg,) = port.of("command_int", mav.MAV_CMD_GUIDED_CHANGE_HEADING)
    w = 9.80665 * math.tan(_step(params)) / 20.0  # the turn rate of the slewed bank
    assert hdg[5] == pytest.approx(20.0 * w, rel=1e-6)  # lateral accel -> bank of one step
    assert hdg[4] == pytest.approx((90.0 - math.degrees(w * ad.lookahead_s)) % 360.0, abs=1e-6)


def test_the_slew_rate_comes_from_the_params(params):
    slow = dataclasses.replace(params, companion=dataclasses.replace(
        params.companion, engage_bank_rate_deg_s=4.0))
    port = RecordingPort()
    ad = ArduPlaneAdapter(port, slow, ORIGIN)
    ad.engage(state(), 10.0)
    ad.command(GuidanceCommand(20.0, 5.0, 0.0, 0.0), state(), 10.0)
    assert _rolls(port)[0] == pytest.approx(-math.radians(4.0) * params.companion.tick_s)
    bad = {s: dataclasses.asdict(getattr(params, s)) for s in
           ("mission", "feasible", "orbit", "tables", "uav", "nmpc", "envelope", "companion")}
    bad["companion"]["engage_bank_rate_deg_s"] = 0.0
    with pytest.raises(ParamsError, match="engage_bank_rate_deg_s"):
        params_from_mapping(bad)
    for rate, tick in ((0.0, 0.5), (-1.0, 0.5), (math.nan, 0.5), (1.0, 0.0)):
        with pytest.raises(ValueError, match="bank slew rate"):
            BankSlew(rate, tick)


def test_altitude_target_leads_by_the_configured_time(params):
    """TECS climbs at about lead / TECS_HDEM_TCONST of the asked rate: a one-tick lead got
    0.13-0.29 of it in SITL (docs/results.md), hence the 1.5 s default."""
    for lead in (0.5, 1.5, 3.0):
        port = RecordingPort()
        ad = ArduPlaneAdapter(port, params, ORIGIN, altitude_lead_s=lead)
        ad.command(GuidanceCommand(20.0, 0.0, 0.0, 2.0), state(), 10.0)
        alt = port.of("command_int", mav.MAV_CMD_GUIDED_CHANGE_ALTITUDE)[0][9]
        assert alt - ORIGIN.alt_m - 80.0 == pytest.approx(2.0 * lead)
    # the default comes from [companion] ardupilot_altitude_lead_s
    lead_p = params.companion.ardupilot_altitude_lead_s
    assert ArduPlaneAdapter(RecordingPort(), params, ORIGIN).altitude_lead_s == lead_p
    other = dataclasses.replace(params, companion=dataclasses.replace(
        params.companion, ardupilot_altitude_lead_s=2.5))
    assert ArduPlaneAdapter(RecordingPort(), other, ORIGIN).altitude_lead_s == 2.5
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="altitude lead"):
            ArduPlaneAdapter(RecordingPort(), params, ORIGIN, altitude_lead_s=bad)


@pytest.mark.parametrize("bad", [0.0, -1.0, 11.0, float("nan"), "1.5"])
def test_params_reject_a_bad_altitude_lead(params, bad):
    base = {s: dataclasses.asdict(getattr(params, s)) for s in (
        "mission", "feasible", "orbit", "tables", "uav", "nmpc", "envelope", "companion")}
    base["companion"]["ardupilot_altitude_lead_s"] = bad
    with pytest.raises(ParamsError, match="ardupilot_altitude_lead_s"):
        params_from_mapping(base)
