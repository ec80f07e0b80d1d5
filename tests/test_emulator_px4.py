"""PX4 personality of the emulator (offboard subset), over real UDP sockets, in sim time."""

from __future__ import annotations

import math
from collections.abc import Iterator

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from sim.autopilot.core import LoiterTarget, VehicleConfig
from sim.autopilot.px4 import AUTO_LOITER, AUTO_RTL, AUTO_TAKEOFF, MODE_OFFBOARD, px4_mode
from sim.world import World
from tests.emulator_link import Link, angle_diff_deg

A, TEMP, DENIED = mav.MAV_RESULT_ACCEPTED, mav.MAV_RESULT_TEMPORARILY_REJECTED, mav.MAV_RESULT_DENIED


def _cfg(**kw: object) -> VehicleConfig:
    base: dict[str, object] = dict(personality="px4", udp_port=0, tcp_port=-1, boot_delay_s=2.0)
    base.update(kw)
    return VehicleConfig(**base)  # type: ignore[arg-type]


@pytest.fixture
def air() -> Iterator[Link]:
    with World([_cfg(start="air", boot_delay_s=0.0)], speedup=None) as w:
        link = Link(w)
        link.pump(1.0)
        yield link
        link.close()


def _offboard_mode(link: Link) -> int | None:
    return link.long(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0)


def _stream_attitude(link: Link, roll_deg: float, seconds: float, thrust: float = 0.55,
                     pitch_deg: float = 2.0) -> None:
    end = link.w.t_s + seconds
    while link.w.t_s < end:
        link.attitude(roll_deg, pitch_deg, type_mask=0x07, thrust=thrust)
        link.pump(0.1)  # 10 Hz stream


def test_heartbeat_is_px4_fixed_wing_and_takeoff_ends_in_loiter() -> None:
    with World([_cfg()], speedup=None) as w:
        link = Link(w)
        link.pump(1.0)
        hb = link.last("HEARTBEAT")
        assert hb.autopilot == mav.MAV_AUTOPILOT_PX4 and hb.type == mav.MAV_TYPE_FIXED_WING
        assert link.long(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == TEMP  # still booting
        link.pump(2.0)
        nan = float("nan")
        assert link.long(mav.MAV_CMD_NAV_TAKEOFF, -1, nan, nan, nan, nan, nan, nan) == A
        assert link.long(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == A
        link.pump(1.1)
        assert link.mode() == AUTO_TAKEOFF
        assert link.pump_until(lambda: link.mode() == AUTO_LOITER, 40.0)
        assert link.rel_alt_m() > 40.0
        assert link.mode() == px4_mode(4, 3)  # main 4 AUTO, sub 3 LOITER


def test_offboard_needs_a_setpoint_stream(air: Link) -> None:
    assert _offboard_mode(air) == TEMP
    texts = [m.text for m in air.log if m.get_type() == "STATUSTEXT"]
    assert any("Offboard" in t for t in texts)
    _stream_attitude(air, 0.0, 1.0)
    air.attitude(0.0, 2.0, type_mask=0x07, thrust=0.55)
    assert _offboard_mode(air) == A
    _stream_attitude(air, 0.0, 1.5)  # the heartbeat (1 Hz) shows the new mode
    assert air.mode() == MODE_OFFBOARD
    assert (air.mode() >> 16) & 0xFF == 6


def test_offboard_attitude_tracked_then_loss_failsafe_rtl(air: Link) -> None:
    _stream_attitude(air, 0.0, 1.0)
    air.attitude(25.0, 2.0, type_mask=0x07, thrust=0.6)
    assert _offboard_mode(air) == A
    _stream_attitude(air, 25.0, 4.0, thrust=0.6)
    assert abs(air.roll_deg() - 25.0) < 2.0
    assert air.mode() == MODE_OFFBOARD
    # thrust is throttle directly
    assert abs(air.last("VFR_HUD").throttle - 60) <= 2
    # stop the stream: AUTO.RTL after COM_OF_LOSS_T (1 s), without a STATUSTEXT
    n_text = len([m for m in air.log if m.get_type() == "STATUSTEXT"])
    t_stop = air.w.t_s
    assert air.pump_until(lambda: air.mode() == AUTO_RTL, 3.0)
    lapse = air.w.t_s - t_stop
    assert 0.9 < lapse < 1.6, lapse
    assert len([m for m in air.log if m.get_type() == "STATUSTEXT"]) == n_text
    # RTL climbs towards RTL_RETURN_ALT (60 m) over home... from 100 m it descends
    air.pump(20.0)
    assert air.rel_alt_m() < 95.0


def test_velocity_only_setpoints_keep_offboard_but_are_ignored(air: Link) -> None:
    _stream_attitude(air, 0.0, 1.0)
    air.attitude(0.0, 2.0, type_mask=0x07, thrust=0.55)
    assert _offboard_mode(air) == A
    mask_vel_only = 0b110111000111  # ignore position, accel, yaw, yaw rate
    h0 = air.rel_alt_m()
    for _ in range(50):
        air.mav.set_position_target_local_ned_send(0, air.sysid, 1, mav.MAV_FRAME_LOCAL_NED,
                                                   mask_vel_only, 0, 0, 0, 0, 15.0, -5.0,
                                                   0, 0, 0, 0, 0)
        air.pump(0.1)
    assert air.mode() == MODE_OFFBOARD
    assert abs(air.rel_alt_m() - h0) < 10.0  # not descending at 5 m/s as asked


def test_offboard_position_setpoint_flown(air: Link) -> None:
    v = air.w.vehicles[0].vehicle
    lat, lon = v.latlon_of(-500.0, 400.0)
    mask_pos_only = 0b110111111000
    def send() -> None:
        air.mav.set_position_target_global_int_send(
            0, air.sysid, 1, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mask_pos_only,
            int(lat * 1e7), int(lon * 1e7), 120.0, 0, 0, 0, 0, 0, 0, 0, 0)
    for _ in range(10):
        send()
        air.pump(0.1)
    assert _offboard_mode(air) == A
    for _ in range(900):
        send()
        air.pump(0.1)
    g = air.last("GLOBAL_POSITION_INT")
    n, e = v.ne_of_latlon(g.lat * 1e-7, g.lon * 1e-7)
    assert math.hypot(n + 500.0, e - 400.0) < 130.0  # loitering about it (NAV_LOITER_RAD 80)
    assert abs(air.rel_alt_m() - 120.0) < 6.0


def test_px4_params_and_bad_mode(air: Link) -> None:
    air.mav.param_request_read_send(air.sysid, 1, b"COM_OF_LOSS_T", -1)
    got = [m for m in air.pump(0.2) if m.get_type() == "PARAM_VALUE"]
    assert got and got[0].param_value == pytest.approx(1.0)
    # Commander: an unknown main mode changes nothing and is ACCEPTED; an unknown AUTO
    # sub-mode, or one whose requirements fail, is TEMPORARILY_REJECTED
    assert air.long(mav.MAV_CMD_DO_SET_MODE, 1, 42, 0) == A
    air.pump(1.1)
    assert air.mode() == AUTO_LOITER
    assert air.long(mav.MAV_CMD_DO_SET_MODE, 1, 4, 77) == TEMP
    assert any("Unsupported auto mode" in m.text for m in air.log if m.get_type() == "STATUSTEXT")
    assert air.long(mav.MAV_CMD_DO_SET_MODE, 1, 4, 4) == TEMP  # AUTO.MISSION without mission
    assert air.long(mav.MAV_CMD_MISSION_START, 0, 0) == DENIED
    assert air.long(mav.MAV_CMD_NAV_RETURN_TO_LAUNCH) == A
    air.pump(1.1)
    assert air.mode() == AUTO_RTL
    assert air.long(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0) == TEMP  # no disarm in flight


def test_a_dive_into_the_ground_is_a_crash_and_the_other_vehicle_flies_on() -> None:
    cfgs = [_cfg(start="air", start_alt_m=40.0, boot_delay_s=0.0),
            _cfg(instance=1, start="air", boot_delay_s=0.0, start_offset_ne_m=(0.0, 300.0))]
    with World(cfgs, speedup=None) as w:
        link = Link(w)
        _stream_attitude(link, 0.0, 1.0)
        link.attitude(0.0, 2.0, type_mask=0x07, thrust=0.6)
        assert _offboard_mode(link) == A
        v = w.vehicles[0].vehicle
        for _ in range(150):
            link.attitude(10.0, -25.0, type_mask=0x07, thrust=1.0)  # nothing stops it
            link.pump(0.1)
            if not v.flying:
                break
        assert not v.flying and not v.armed
        assert any("crash" in m.text for m in link.log if m.get_type() == "STATUSTEXT")
        g = link.last("GLOBAL_POSITION_INT")
        n, e = v.ne_of_latlon(g.lat * 1e-7, g.lon * 1e-7)
        assert math.hypot(n, e) > 50.0  # it lies where it hit, not back at home
        link.pump(2.0)
        assert w.vehicles[1].vehicle.flying
        link.close()


def test_com_of_loss_t_is_a_parameter(air: Link) -> None:
    air.mav.param_set_send(air.sysid, 1, b"COM_OF_LOSS_T", 2.5, mav.MAV_PARAM_TYPE_REAL32)
    got = [m for m in air.pump(0.2) if m.get_type() == "PARAM_VALUE"]
    assert got and got[0].param_value == pytest.approx(2.5)
    _stream_attitude(air, 0.0, 1.0)
    air.attitude(0.0, 2.0, type_mask=0x07, thrust=0.55)
    assert _offboard_mode(air) == A
    _stream_attitude(air, 0.0, 1.5)
    t_stop = air.w.t_s
    assert air.pump_until(lambda: air.mode() == AUTO_RTL, 5.0)
    assert 2.3 < air.w.t_s - t_stop < 3.7
    assert air.w.states()[0].airspeed_m_s > 10.0


def test_offboard_position_velocity_setpoint_follows_the_line(air: Link) -> None:
    # a line through (north 0, east 300) heading east (velocity 20 m/s east), local NED
    mask_pos_vel = 0b110111000000  # position + velocity, no accel/yaw
    def send() -> None:
        air.mav.set_position_target_local_ned_send(0, air.sysid, 1, mav.MAV_FRAME_LOCAL_NED,
                                                   mask_pos_vel, 0.0, 300.0, -110.0,
                                                   0.0, 20.0, 0.0, 0, 0, 0, 0, 0)
    for _ in range(10):
        send()
        air.pump(0.1)
    assert _offboard_mode(air) == A
    for _ in range(400):
        send()
        air.pump(0.1)
    v = air.w.vehicles[0].vehicle
    g = air.last("GLOBAL_POSITION_INT")
    n, _e = v.ne_of_latlon(g.lat * 1e-7, g.lon * 1e-7)
    assert abs(n) < 15.0  # on the line (north = 0)...
    assert abs(angle_diff_deg(air.cog_deg(), 90.0)) < 8.0  # ...flying east along it
    assert abs(air.rel_alt_m() - 110.0) < 5.0


def _loiter_of(link: Link) -> LoiterTarget | None:  # the vehicle's loiter target
    return link.w.vehicles[0].vehicle.loiter


def test_air_start_flies_on_along_a_clockwise_circle_through_its_start() -> None:
    # not banking hard onto a circle centred on itself: tangent to the start heading (north)
    with World([_cfg(start="air", boot_delay_s=0.0, start_heading_deg=0.0)], speedup=None) as w:
        link = Link(w)
        link.pump(0.1)
        lt, v = _loiter_of(link), w.vehicles[0].vehicle
        assert v.mode == AUTO_LOITER and not lt.ccw
        assert (lt.north_m, lt.east_m) == pytest.approx((0.0, 80.0), abs=2.5)  # off the right wing
        link.pump(4.0)
        st = w.states()[0]
        assert 15.0 < math.degrees(st.roll_rad) < 40.0  # a gentle right turn (27 deg on r 80)
        n, e = v.ne_of(st)
        assert abs(math.hypot(n - lt.north_m, e - lt.east_m) - 80.0) < 5.0
        link.close()


def test_do_orbit_counter_clockwise_and_its_altitude_frame(air: Link) -> None:
    v = air.w.vehicles[0].vehicle
    lat, lon = v.latlon_of(200.0, 100.0)
    home = v.home_alt_amsl_m
    assert air.int_(mav.MAV_CMD_DO_ORBIT, -45.0, math.nan, math.nan, math.nan,
                    int(lat * 1e7), int(lon * 1e7), home + 90.0, frame=mav.MAV_FRAME_GLOBAL) == A
    lt = _loiter_of(air)
    assert v.mode == AUTO_LOITER and lt.ccw and lt.radius_m == 45.0
    assert lt.alt_amsl_m == pytest.approx(home + 90.0)  # AMSL in MAV_FRAME_GLOBAL
    assert air.int_(mav.MAV_CMD_DO_ORBIT, 60.0, math.nan, math.nan, math.nan,
                    int(lat * 1e7), int(lon * 1e7), 70.0) == A  # relative frame
    lt = _loiter_of(air)
    assert not lt.ccw and lt.radius_m == 60.0 and lt.alt_amsl_m == pytest.approx(home + 70.0)
    air.pump(40.0)
    g = air.last("GLOBAL_POSITION_INT")
    n, e = v.ne_of_latlon(g.lat * 1e-7, g.lon * 1e-7)
    assert abs(math.hypot(n - 200.0, e - 100.0) - 60.0) < 10.0


def test_do_reposition_holds_clockwise_at_nav_loiter_rad_as_stock_px4(air: Link) -> None:
    # stock PX4 takes neither a radius (param3) nor a direction (param4 is a yaw) from it
    v = air.w.vehicles[0].vehicle
    lat, lon = v.latlon_of(-100.0, 50.0)
    assert air.int_(mav.MAV_CMD_DO_REPOSITION, -1.0, 1.0, 45.0, -1.0,
                    int(lat * 1e7), int(lon * 1e7), 80.0) == A
    lt = _loiter_of(air)
    assert v.mode == AUTO_LOITER and not lt.ccw and lt.radius_m == 80.0
    assert lt.alt_amsl_m == pytest.approx(v.home_alt_amsl_m + 80.0)
