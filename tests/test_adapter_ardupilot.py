"""ArduPlane GUIDED adapter: what goes on the wire, the envelope clamp, hold, release."""

from __future__ import annotations

import math

import pytest
from pymavlink import mavutil

from companion.adapters import ArduPlaneAdapter, CommandRefused, make_adapter
from companion.adapters.base import quaternion_to_euler
from companion.clock import ManualClock
from companion.datatypes import GuidanceCommand, Orbit, VehicleState
from companion.mavlink_link import MavlinkLink, parse_connection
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
    ad.command(GuidanceCommand(22.0, w, 0.0, 2.0), state(turn_rate_rad_s=w), 10.0)
    (spd,) = port.of("command_int", mav.MAV_CMD_GUIDED_CHANGE_SPEED)
    assert spd[3] == mav.SPEED_TYPE_AIRSPEED and spd[4] == 22.0 and spd[5] == 0.0
    (att,) = port.of("attitude")
    assert att[1] == 198  # roll only: TECS keeps pitch and throttle
    roll, pitch, yaw = quaternion_to_euler(att[2])
    assert roll == pytest.approx(-math.atan(20.0 * w / 9.80665), abs=1e-6)  # CCW: left wing down
    assert pitch == pytest.approx(0.0) and yaw == pytest.approx(0.0)  # q's yaw goes to rudder
    (alt,) = port.of("command_int", mav.MAV_CMD_GUIDED_CHANGE_ALTITUDE)
    assert alt[2] == mav.MAV_FRAME_GLOBAL and alt[5] == 0.0  # AMSL, no rate (issue 33846)
    assert alt[9] == pytest.approx(ORIGIN.alt_m + 80.0 + 2.0 * params.companion.tick_s)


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
    ad.command(GuidanceCommand(99.0, 5.0, 0.0, 40.0), state(), 10.0)
    assert port.of("command_int", mav.MAV_CMD_GUIDED_CHANGE_SPEED)[0][4] == env.airspeed_max_m_s
    roll = quaternion_to_euler(port.of("attitude")[0][2])[0]
    assert roll == pytest.approx(-math.radians(env.bank_max_deg))
    alt = port.of("command_int", mav.MAV_CMD_GUIDED_CHANGE_ALTITUDE)[0][9]
    assert alt - 80.0 == pytest.approx(env.climb_max_m_s * params.companion.tick_s)
    port.calls.clear()
    ad.command(GuidanceCommand(1.0, -5.0, 0.0, -40.0), state(), 11.0)
    assert port.of("command_int", mav.MAV_CMD_GUIDED_CHANGE_SPEED)[0][4] == env.airspeed_min_m_s
    assert quaternion_to_euler(port.of("attitude")[0][2])[0] == pytest.approx(
        math.radians(env.bank_max_deg))
    alt = port.of("command_int", mav.MAV_CMD_GUIDED_CHANGE_ALTITUDE)[0][9]
    assert alt - 80.0 == pytest.approx(-env.sink_max_m_s * params.companion.tick_s)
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
    for k in range(8):  # the plane turns at 0.75 of what the bank should give (measured)
        ad.command(GuidanceCommand(20.0, w, 0.0, 0.0), state(turn_rate_rad_s=0.75 * w),
                   10.0 + 0.5 * k)
    rolls = [quaternion_to_euler(c[2])[0] for c in port.of("attitude")]
    assert rolls[-1] < rolls[0] - math.radians(3)  # banks harder (left) to reach the rate


def test_heading_option_and_pitch_option(params):
    port = RecordingPort()
    ad = ArduPlaneAdapter(port, params, ORIGIN, turn="heading", climb="pitch")
    ad.command(GuidanceCommand(20.0, 0.2, 0.0, 2.0), state(chi_rad=0.0), 10.0)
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
    assert rep[4] == mav.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE and rep[5] == 45.0 - 16.0
    assert ad.stream(state(), 14.0) == []  # nothing more after handing back
    with pytest.raises(CommandRefused):
        ad.hold(Orbit(float("nan"), 0.0, 90.0, 45.0), state(), 12.0)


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
        ad.command(GuidanceCommand(21.0, 0.25, 0.0, 1.0), link.state(), clock.now())
        peer.poll(0.4)
        att = peer.of_type("SET_ATTITUDE_TARGET")
        assert att and att[0].type_mask == 198 and att[0].target_system == 1
        roll = quaternion_to_euler(tuple(att[0].q))[0]
        assert roll == pytest.approx(-math.atan(20.0 * 0.25 / 9.80665), abs=1e-5)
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
    assert alt - 80.0 == pytest.approx(-2.0 * params.companion.tick_s)
