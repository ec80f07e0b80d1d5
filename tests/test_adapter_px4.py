"""PX4 offboard adapter: attitude+thrust stream with its own speed loop, position+velocity
option, priming, hold, stall guard, envelope."""

from __future__ import annotations

import math

import pytest
from pymavlink import mavutil

from companion.adapters import CommandRefused, Px4Adapter
from companion.adapters.base import quaternion_to_euler
from companion.datatypes import GuidanceCommand, Orbit
from tests._companion_peer import ORIGIN
from tests.test_adapter_ardupilot import RecordingPort, state

mav = mavutil.mavlink


def px4_state(**kw):
    kw.setdefault("mode", "OFFBOARD")
    return state(**kw)


def test_streams_attitude_and_thrust_at_the_set_rate(params):
    port = RecordingPort()
    ad = Px4Adapter(port, params, ORIGIN, stream_hz=10.0)
    ad.command(GuidanceCommand(20.0, 0.2, 0.0, 0.0), px4_state(), 10.0)
    t = 10.0
    while t < 10.5 - 1e-9:
        t += 0.02
        ad.stream(px4_state(), t)
    att = port.of("attitude")
    assert 5 <= len(att) <= 6  # 10 Hz between 2 Hz solves
    assert all(a[1] == 0x07 for a in att)
    roll = quaternion_to_euler(att[0][2])[0]
    assert roll == pytest.approx(-math.atan(20.0 * 0.2 / 9.80665), abs=1e-6)
    assert all(0.0 <= a[3] <= 1.0 for a in att)


def test_speed_loop_raises_thrust_when_slow_and_stall_guard(params):
    port = RecordingPort()
    ad = Px4Adapter(port, params, ORIGIN)
    ad.command(GuidanceCommand(22.0, 0.0, 0.0, 0.0), px4_state(airspeed_m_s=22.0), 10.0)
    port2 = RecordingPort()
    ad2 = Px4Adapter(port2, params, ORIGIN)
    ad2.command(GuidanceCommand(22.0, 0.0, 0.0, 0.0), px4_state(airspeed_m_s=16.0), 10.0)
    assert port2.of("attitude")[0][3] > port.of("attitude")[0][3]
    port3 = RecordingPort()
    ad3 = Px4Adapter(port3, params, ORIGIN)
    ad3.command(GuidanceCommand(20.0, 0.0, 0.0, 4.0), px4_state(airspeed_m_s=9.0), 10.0)
    (a,) = port3.of("attitude")
    assert a[3] == 1.0 and quaternion_to_euler(a[2])[1] <= 0.0  # nose down, full throttle


def test_stream_stops_without_fresh_commands(params):
    port = RecordingPort()
    ad = Px4Adapter(port, params, ORIGIN)
    ad.command(GuidanceCommand(20.0, 0.0, 0.0, 0.0), px4_state(), 10.0)
    assert ad.stream(px4_state(), 12.5) == []  # 2.5 s without a command: PX4 fails safe
    assert ad.stream(px4_state(), 12.7) == []


def test_position_velocity_option_follows_the_plan(params):
    port = RecordingPort()
    ad = Px4Adapter(port, params, ORIGIN, method="position", lookahead_s=1.0)
    plan = tuple((10.0 + 0.5 * k, 20.0 * 0.5 * k, 0.0, 80.0 + 0.5 * k) for k in range(7))
    ad.command(GuidanceCommand(20.0, 0.0, 0.0, 1.0), px4_state(), 10.0, plan)
    (p,) = port.of("position")
    assert p[1] == 64 | 128 | 256 | 1024 | 2048
    lat, lon, _ = ORIGIN.enu_to_mavlink((20.0, 0.0, 81.0))
    assert abs(p[2] - lat) <= 2 and abs(p[3] - lon) <= 2
    assert p[4] == pytest.approx(81.0, abs=0.01)
    vn, ve, vd = p[5]
    assert ve == pytest.approx(20.0) and vn == pytest.approx(0.0, abs=1e-9)
    assert vd == pytest.approx(-1.0)


def test_prime_hold_release_and_refusals(params):
    port = RecordingPort()
    ad = Px4Adapter(port, params, ORIGIN)
    ad.prime(px4_state(mode="AUTO.LOITER", x_m=5.0), 1.0)
    (p,) = port.of("position")
    assert p[1] & 8 and p[1] & 16 and p[1] & 32  # position only: velocity ignored
    port.calls.clear()
    ad.hold(Orbit(10.0, 20.0, 90.0, 45.0), px4_state(), 2.0)
    (rep,) = port.of("command_int", mav.MAV_CMD_DO_REPOSITION)
    (mode,) = port.of("command_long", mav.MAV_CMD_DO_SET_MODE)
    assert (rep[7], rep[8]) == ORIGIN.enu_to_mavlink((10.0, 20.0, 90.0))[:2]
    assert mode[2:5] == (1.0, 4.0, 3.0)  # AUTO.LOITER = PX4 Hold
    assert ad.stream(px4_state(), 2.1) == []
    with pytest.raises(CommandRefused):
        ad.command(GuidanceCommand(20.0, math.inf, 0.0, 0.0), px4_state(), 3.0)
    with pytest.raises(CommandRefused):
        ad.command(GuidanceCommand(20.0, 0.0, 0.0, 0.0), px4_state(), 3.0,
                   ((3.0, math.nan, 0.0, 0.0),))
    assert ad.refused == 2
    with pytest.raises(ValueError, match="COM_OF_LOSS_T"):
        Px4Adapter(port, params, ORIGIN, stream_hz=2.0)
