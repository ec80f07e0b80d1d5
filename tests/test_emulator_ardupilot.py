"""ArduPlane personality of the emulator, over real UDP/TCP sockets, in simulator time."""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterator

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from sim.autopilot.ardupilot import GUIDED, LOITER, MANUAL, TAKEOFF
from sim.autopilot.core import VehicleConfig
from sim.world import World
from tests.emulator_link import Link, angle_diff_deg

A, DENIED, FAILED, UNSUP = (mav.MAV_RESULT_ACCEPTED, mav.MAV_RESULT_DENIED,
                            mav.MAV_RESULT_FAILED, mav.MAV_RESULT_UNSUPPORTED)


def _cfg(**kw: object) -> VehicleConfig:
    base: dict[str, object] = dict(udp_port=0, tcp_port=0, boot_delay_s=3.0)
    base.update(kw)
    return VehicleConfig(**base)  # type: ignore[arg-type]


@pytest.fixture
def air() -> Iterator[Link]:
    """A vehicle flying in GUIDED at 100 m, 20 m/s (booted)."""
    with World([_cfg(start="air", boot_delay_s=0.0)], speedup=None) as w:
        link = Link(w)
        link.pump(1.0)
        yield link
        link.close()


def test_boot_heartbeat_rates_and_sim_time() -> None:
    with World([_cfg()], speedup=None) as w:
        link = Link(w)
        msgs = link.pump(10.0)
        n = Counter(m.get_type() for m in msgs)
        hb = link.last("HEARTBEAT")
        assert hb.type == mav.MAV_TYPE_FIXED_WING
        assert hb.autopilot == mav.MAV_AUTOPILOT_ARDUPILOTMEGA
        assert hb.custom_mode == MANUAL
        assert hb.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        assert not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
        # realistic rates in simulator time (the first second may miss a message)
        assert 9 <= n["HEARTBEAT"] <= 11
        assert 90 <= n["GLOBAL_POSITION_INT"] <= 101
        assert 90 <= n["ATTITUDE"] <= 101
        assert 35 <= n["VFR_HUD"] <= 41
        assert 9 <= n["SYS_STATUS"] <= 11
        assert n["SYSTEM_TIME"] >= 18
        st = link.last("SYSTEM_TIME")
        assert abs(st.time_boot_ms / 1000.0 - w.t_s) < 0.6
        att = link.last("ATTITUDE")
        assert abs(att.time_boot_ms / 1000.0 - w.t_s) < 0.2
        link.close()


def test_arming_refused_during_boot_then_takeoff_to_loiter() -> None:
    with World([_cfg(boot_delay_s=5.0)], speedup=None) as w:
        link = Link(w)
        link.pump(0.5)
        assert link.long(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == FAILED
        texts = [m.text for m in link.log if m.get_type() == "STATUSTEXT"]
        assert any(t.startswith("PreArm") for t in texts)
        link.pump(5.0)
        assert link.long(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == A
        assert link.last("HEARTBEAT") is not None
        link.pump(1.1)
        assert link.last("HEARTBEAT").base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
        assert link.set_mode(TAKEOFF) == A
        link.pump(5.0)
        assert link.last("EXTENDED_SYS_STATE").landed_state == mav.MAV_LANDED_STATE_TAKEOFF
        link.pump(20.0)
        assert link.mode() == TAKEOFF
        assert abs(link.rel_alt_m() - 50.0) < 5.0  # TKOFF_ALT
        assert any("Takeoff complete" in m.text for m in link.log if m.get_type() == "STATUSTEXT")
        # loitering: the course keeps turning
        c0 = link.cog_deg()
        link.pump(5.0)
        assert abs(angle_diff_deg(link.cog_deg(), c0)) > 20.0
        # no disarm while flying, unless forced
        assert link.long(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0) == FAILED
        link.close()


def test_mode_changes_and_bad_mode(air: Link) -> None:
    assert air.mode() == GUIDED
    assert air.set_mode(LOITER) == A
    air.pump(1.1)
    assert air.mode() == LOITER
    assert air.set_mode(99) == FAILED
    # SET_MODE message is ACKed with the message id as command
    air.mav.set_mode_send(air.sysid, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED)
    msgs = air.pump(1.1)
    acks = [m for m in msgs if m.get_type() == "COMMAND_ACK" and m.command == 11]
    assert acks and acks[0].result == A
    assert air.mode() == GUIDED
    assert air.long(31999) == UNSUP  # unknown command
    assert air.long(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 50) == FAILED  # QuadPlane only
    hb = air.last("HEARTBEAT")  # GCS_MAVLINK_Plane::base_mode(): GUIDED, never AUTO
    assert hb.base_mode & mav.MAV_MODE_FLAG_GUIDED_ENABLED
    assert not hb.base_mode & mav.MAV_MODE_FLAG_AUTO_ENABLED
    assert hb.system_status == mav.MAV_STATE_ACTIVE
    assert air.set_mode(LOITER) == A
    assert air.long(mav.MAV_CMD_DO_CHANGE_SPEED, 0, 22) == FAILED  # only GUIDED/AUTO
    assert air.set_mode(GUIDED) == A
    assert air.long(mav.MAV_CMD_DO_CHANGE_SPEED, 0, 22) == A
    assert air.long(mav.MAV_CMD_DO_CHANGE_SPEED, 0, 45) == FAILED


def test_change_speed_accepted_refused_and_flown(air: Link) -> None:
    cmd = mav.MAV_CMD_GUIDED_CHANGE_SPEED
    assert air.long(cmd, 1, 25) == DENIED  # ground speed
    assert air.long(cmd, 0, 35) == FAILED  # above AIRSPEED_MAX 30
    assert air.long(cmd, 0, 8) == FAILED  # below AIRSPEED_MIN 10
    assert air.int_(cmd, 0, 26, 0) == A  # COMMAND_INT
    air.pump(10.0)
    assert abs(air.airspeed() - 26.0) < 1.0
    assert air.long(cmd, 0, 16, 0) == A  # COMMAND_LONG
    air.pump(12.0)
    assert abs(air.airspeed() - 16.0) < 1.0
    # only in GUIDED
    assert air.set_mode(LOITER) == A
    assert air.long(cmd, 0, 20) == FAILED


def test_change_speed_param3_is_an_acceleration(air: Link) -> None:
    assert air.int_(mav.MAV_CMD_GUIDED_CHANGE_SPEED, 0, 26, 0.5) == A
    air.pump(4.0)
    v = air.airspeed()
    assert 20.8 < v < 23.5  # about 0.5 m/s^2 for 4 s, not a jump to 26


def test_change_altitude(air: Link) -> None:
    cmd = mav.MAV_CMD_GUIDED_CHANGE_ALTITUDE
    assert air.int_(cmd, z=150.0, frame=mav.MAV_FRAME_LOCAL_NED) == DENIED
    assert air.int_(cmd, z=0.0) == DENIED
    h0 = air.rel_alt_m()
    assert air.int_(cmd, z=h0 + 30.0) == A
    air.pump(4.0)
    climb = (air.rel_alt_m() - h0) / 4.0
    # TECS_HDEM_TCONST (3 s, ArduPlane's default) lags the demand, the climb builds up
    # towards TECS_CLMB_MAX (5 m/s): about 2.2 m/s on average over the first 4 s
    assert 1.5 < climb < 5.0
    air.pump(12.0)
    assert abs(air.rel_alt_m() - (h0 + 30.0)) < 2.5
    air.set_mode(LOITER)
    assert air.int_(cmd, z=200.0) == FAILED


def test_change_heading_bank_limit_and_hold(air: Link) -> None:
    cmd = mav.MAV_CMD_GUIDED_CHANGE_HEADING
    assert air.long(cmd, 0, 360, 5) == DENIED
    assert air.long(cmd, 3, 90, 5) == DENIED
    target = (air.cog_deg() + 150.0) % 360.0
    assert air.long(cmd, 0, target, 5.66) == A
    rolls = []
    for _ in range(30):
        air.pump(0.1)
        rolls.append(abs(air.roll_deg()))
    # 5.66 m/s^2 -> bank atan(a/g) = 30 deg
    assert 27.0 < max(rolls[10:]) < 33.5
    assert air.pump_until(lambda: abs(angle_diff_deg(air.cog_deg(), target)) < 3.0, 20.0)
    air.pump(4.0)
    assert abs(angle_diff_deg(air.cog_deg(), target)) < 3.0  # holds the heading...
    assert abs(air.roll_deg()) < 3.0  # ...wings level
    assert air.long(cmd, 2, 0, 0) == A  # param1 = 2 cancels: back to the guided loiter point
    air.pump(20.0)
    assert abs(angle_diff_deg(air.cog_deg(), target)) > 20.0


def test_roll_override_lapses_after_guided_timeout(air: Link) -> None:
    air.long(mav.MAV_CMD_GUIDED_CHANGE_HEADING, 0, air.cog_deg(), 5)
    air.pump(3.0)
    assert abs(air.roll_deg()) < 3.0
    air.attitude(35.0)  # type_mask 198: roll only
    t_sent = air.w.t_s
    held = []
    while air.w.t_s < t_sent + 5.0:
        air.pump(0.1)
        held.append((air.w.t_s - t_sent, air.roll_deg()))
    during = [r for t, r in held if 1.0 < t < 2.9]
    after = [r for t, r in held if t > 4.0]
    assert min(during) > 30.0
    # GUIDED_TIMEOUT 3 s, then the heading hold resumes and banks back the other way
    assert max(after) < 5.0 and min(after) < -15.0
    # no ACK for SET_ATTITUDE_TARGET
    assert not [m for m in air.log if m.get_type() == "COMMAND_ACK" and m.command == 82]


def test_attitude_target_ignored_outside_guided(air: Link) -> None:
    air.set_mode(LOITER)
    air.pump(30.0)  # settled on the loiter circle
    before = air.roll_deg()
    rolls = []
    for _ in range(10):
        air.attitude(-40.0)
        air.pump(0.2)
        rolls.append(air.roll_deg())
    assert max(abs(r - before) for r in rolls) < 5.0
    assert min(rolls) > 0  # still the clockwise loiter bank, never -40


def test_reposition(air: Link) -> None:
    cmd = mav.MAV_CMD_DO_REPOSITION
    v = air.w.vehicles[0].vehicle
    lat, lon = v.latlon_of(400.0, 300.0)
    assert air.long(cmd, -1, 1, 80, 0, lat, lon, 100) == UNSUP  # COMMAND_LONG
    assert air.int_(cmd, -1, 0, 80, 0, 0, 0, 100.0) == DENIED  # no position
    air.set_mode(LOITER)
    assert air.int_(cmd, -1, 0, 80, 0, int(lat * 1e7), int(lon * 1e7), 100.0) == FAILED
    assert air.int_(cmd, -1, 1, 80, 0, int(lat * 1e7), int(lon * 1e7), 100.0) == A
    air.pump(1.1)
    assert air.mode() == GUIDED
    air.pump(60.0)
    dists = []
    for _ in range(40):
        air.pump(0.5)
        g = air.last("GLOBAL_POSITION_INT")
        n, e = v.ne_of_latlon(g.lat * 1e-7, g.lon * 1e-7)
        dists.append(math.hypot(n - 400.0, e - 300.0))
    mean = sum(dists) / len(dists)
    assert 70.0 < mean < 100.0, mean


def test_targets_reset_on_mode_change(air: Link) -> None:
    assert air.int_(mav.MAV_CMD_GUIDED_CHANGE_SPEED, 0, 27, 0) == A
    air.pump(8.0)
    assert air.airspeed() > 25.5
    air.set_mode(LOITER)
    air.set_mode(GUIDED)
    air.pump(10.0)
    assert abs(air.airspeed() - 20.0) < 1.5  # back to AIRSPEED_CRUISE


def test_params_read_set_and_unknown(air: Link) -> None:
    for name, value in (("GUIDED_TIMEOUT", 3.0), ("AIRSPEED_MIN", 10.0), ("AIRSPEED_MAX", 30.0),
                        ("ROLL_LIMIT_DEG", 45.0), ("TECS_CLMB_MAX", 5.0), ("TECS_SINK_MAX", 5.0)):
        air.mav.param_request_read_send(air.sysid, 1, name.encode(), -1)
        got = [m for m in air.pump(0.2) if m.get_type() == "PARAM_VALUE"]
        assert got and got[0].param_id == name and got[0].param_value == pytest.approx(value)
    air.mav.param_request_read_send(air.sysid, 1, b"NO_SUCH_PARAM", -1)
    assert not [m for m in air.pump(0.3) if m.get_type() == "PARAM_VALUE"]
    air.mav.param_set_send(air.sysid, 1, b"GUIDED_TIMEOUT", 1.0, mav.MAV_PARAM_TYPE_REAL32)
    got = [m for m in air.pump(0.2) if m.get_type() == "PARAM_VALUE"]
    assert got and got[0].param_value == pytest.approx(1.0)
    # the new timeout is used: a roll override now lapses after 1 s
    air.long(mav.MAV_CMD_GUIDED_CHANGE_HEADING, 0, air.cog_deg(), 5)
    air.pump(3.0)
    air.attitude(35.0)
    air.pump(0.9)
    assert air.roll_deg() > 25.0
    air.pump(2.0)
    assert air.roll_deg() < 10.0


def test_tcp_link_and_garbage() -> None:
    with World([_cfg(start="air")], speedup=None) as w:
        tcp = Link(w, tcp=True)
        tcp.pump(1.5)
        assert tcp.last("HEARTBEAT") is not None
        # garbage on the UDP port is counted and dropped, never a crash
        import socket

        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.sendto(b"\xfd\x09garbage-not-mavlink" * 5, ("127.0.0.1", w.vehicles[0].udp_port))
        s.close()
        tcp.pump(0.5)
        assert tcp.set_mode(LOITER) == A
        tcp.pump(1.1)
        assert tcp.mode() == LOITER
        tcp.close()


def test_two_vehicles_distinct_ids_and_ports() -> None:
    cfgs = [_cfg(instance=0, start="air"), _cfg(instance=1, start="air",
                                               start_offset_ne_m=(0.0, 300.0))]
    with World(cfgs, speedup=None) as w:
        a, b = Link(w, 0), Link(w, 1)
        a.pump(1.5)
        b.pump(0.1)
        assert {m.get_srcSystem() for m in a.log} == {1}
        assert a.last("HEARTBEAT") is not None and b.last("HEARTBEAT") is not None
        assert w.vehicles[0].udp_port != w.vehicles[1].udp_port
        assert a.set_mode(LOITER) == A
        b.pump(1.1)
        assert b.mode() == GUIDED
        a.close()
        b.close()


def test_port_convention_and_bad_config() -> None:
    c = VehicleConfig(instance=2)
    assert (c.port_udp(), c.port_tcp(), c.system_id) == (14570, 5780, 3)
    from sim.autopilot.core import VehicleConfigError

    with pytest.raises(VehicleConfigError, match="personality"):
        VehicleConfig(personality="inav")
    with pytest.raises(VehicleConfigError, match="start"):
        VehicleConfig(start="water")
    with pytest.raises(VehicleConfigError, match="unknown ardupilot parameter"):
        World([_cfg(params={"NO_SUCH": 1.0})])
    with pytest.raises(VehicleConfigError, match="not a finite"):
        World([_cfg(params={"GUIDED_TIMEOUT": float("nan")})])
    with pytest.raises(ValueError, match="system ids"):
        World([_cfg(), _cfg()])


def test_air_start_at_its_spot_and_heading() -> None:
    cfg = _cfg(start="air", start_offset_ne_m=(200.0, -100.0), start_heading_deg=135.0,
               start_alt_m=80.0)
    with World([cfg], speedup=None) as w:
        link = Link(w)
        link.pump(0.5)
        g = link.last("GLOBAL_POSITION_INT")
        v = w.vehicles[0].vehicle
        n, e = v.ne_of_latlon(g.lat * 1e-7, g.lon * 1e-7)
        assert math.hypot(n - 200.0, e + 100.0) < 20.0
        assert abs(angle_diff_deg(g.hdg / 100.0, 135.0)) < 5.0
        assert abs(link.rel_alt_m() - 80.0) < 3.0
        assert link.mode() == GUIDED
        assert link.last("HEARTBEAT").base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
        link.close()


def test_attitude_target_thrust_and_full_quaternion(air: Link) -> None:
    air.long(mav.MAV_CMD_GUIDED_CHANGE_HEADING, 0, air.cog_deg(), 5)
    air.pump(2.0)
    # roll + thrust (type_mask 134: attitude ignored, roll taken from q, thrust used)
    for _ in range(15):
        air.attitude(20.0, type_mask=134, thrust=0.9)
        air.pump(0.2)
    assert abs(air.last("VFR_HUD").throttle - 90) <= 1  # thrust is throttle, TECS bypassed
    assert abs(air.roll_deg() - 20.0) < 3.0
    # type_mask 0: roll, pitch (and yaw -> rudder) all from q
    for _ in range(15):
        air.attitude(-15.0, pitch_deg=8.0, type_mask=0, thrust=0.7)
        air.pump(0.2)
    att = air.last("ATTITUDE")
    assert abs(math.degrees(att.roll) + 15.0) < 3.0
    assert abs(math.degrees(att.pitch) - 8.0) < 2.5


def test_position_target_local_offset_moves_the_altitude(air: Link) -> None:
    h0 = air.rel_alt_m()
    mask = 0b110111111000
    air.mav.set_position_target_local_ned_send(0, air.sysid, 1, mav.MAV_FRAME_LOCAL_NED, mask,
                                               0, 0, -30.0, 0, 0, 0, 0, 0, 0, 0, 0)
    air.pump(8.0)
    assert abs(air.rel_alt_m() - h0) < 3.0  # LOCAL_NED: ignored
    air.mav.set_position_target_local_ned_send(0, air.sysid, 1, mav.MAV_FRAME_LOCAL_OFFSET_NED,
                                               mask, 0, 0, -20.0, 0, 0, 0, 0, 0, 0, 0, 0)
    air.pump(12.0)
    assert abs(air.rel_alt_m() - (h0 + 20.0)) < 3.0
    assert any(m.text.startswith("Change alt to") for m in air.log if m.get_type() == "STATUSTEXT")


def test_do_change_altitude_moves_the_loiter_point(air: Link) -> None:
    cmd = mav.MAV_CMD_DO_CHANGE_ALTITUDE
    assert air.int_(cmd, 150.0, mav.MAV_FRAME_LOCAL_NED) == DENIED
    assert air.set_mode(LOITER) == A
    h0 = air.rel_alt_m()
    assert air.int_(cmd, h0 - 30.0, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT) == A  # any mode
    air.pump(15.0)
    assert abs(air.rel_alt_m() - (h0 - 30.0)) < 3.0


def test_position_target_takes_only_the_altitude(air: Link) -> None:
    h0 = air.rel_alt_m()
    v = air.w.vehicles[0].vehicle
    lat, lon = v.latlon_of(2000.0, 2000.0)
    mask = 0b110111111000  # position only
    air.mav.set_position_target_global_int_send(0, air.sysid, 1,
                                                mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mask,
                                                int(lat * 1e7), int(lon * 1e7), h0 + 25.0,
                                                0, 0, 0, 0, 0, 0, 0, 0)
    air.pump(15.0)
    assert abs(air.rel_alt_m() - (h0 + 25.0)) < 2.5
    air.mav.set_position_target_global_int_send(0, air.sysid, 1, mav.MAV_FRAME_LOCAL_NED, mask,
                                                0, 0, 10.0, 0, 0, 0, 0, 0, 0, 0, 0)
    air.pump(0.5)
    assert any("Invalid coord frame" in m.text for m in air.log if m.get_type() == "STATUSTEXT")
    g = air.last("GLOBAL_POSITION_INT")
    n, e = v.ne_of_latlon(g.lat * 1e-7, g.lon * 1e-7)
    assert math.hypot(n, e) < 250.0  # still loitering near its entry point, not flying off


def test_reposition_radius_and_direction(air: Link) -> None:
    v = air.w.vehicles[0].vehicle
    lat, lon = v.latlon_of(0.0, 0.0)
    assert air.int_(mav.MAV_CMD_DO_REPOSITION, -1, 1, 120, -1, int(lat * 1e7), int(lon * 1e7),
                    100.0) == A
    air.pump(40.0)
    d, turn = [], []
    prev = None
    for _ in range(60):
        air.pump(0.5)
        g = air.last("GLOBAL_POSITION_INT")
        n, e = v.ne_of_latlon(g.lat * 1e-7, g.lon * 1e-7)
        d.append(math.hypot(n, e))
        c = air.cog_deg()
        if prev is not None:
            turn.append(angle_diff_deg(c, prev))
        prev = c
    assert 105.0 < sum(d) / len(d) < 140.0
    assert sum(turn) < -100.0  # param4 < 0: counter-clockwise


def test_heading_vs_course_in_a_crosswind() -> None:
    from sim.fdm import Wind

    cfg = _cfg(start="air", boot_delay_s=0.0, wind=Wind(7.0, 270.0))  # blows towards east
    with World([cfg], speedup=None) as w:
        link = Link(w)
        link.pump(1.0)
        cmd = mav.MAV_CMD_GUIDED_CHANGE_HEADING
        assert link.long(cmd, mav.HEADING_TYPE_COURSE_OVER_GROUND, 0.0, 5.0) == A
        link.pump(25.0)
        assert abs(angle_diff_deg(link.cog_deg(), 0.0)) < 4.0  # the track points north...
        yaw = math.degrees(link.last("ATTITUDE").yaw) % 360.0
        assert angle_diff_deg(yaw, 0.0) < -10.0  # ...crabbing into the wind (nose west)
        assert link.long(cmd, mav.HEADING_TYPE_HEADING, 0.0, 5.0) == A
        link.pump(20.0)
        yaw = math.degrees(link.last("ATTITUDE").yaw) % 360.0
        assert abs(angle_diff_deg(yaw, 0.0)) < 4.0  # the nose points north...
        assert angle_diff_deg(link.cog_deg(), 0.0) > 10.0  # ...and the track drifts east
        link.close()


def test_nan_and_garbage_fields_are_refused_not_a_crash(air: Link) -> None:
    nan = float("nan")
    assert air.long(mav.MAV_CMD_DO_SET_MODE, nan, nan) == UNSUP  # no custom-mode flag
    assert air.long(mav.MAV_CMD_DO_SET_MODE, 1, nan) == FAILED
    assert air.long(mav.MAV_CMD_COMPONENT_ARM_DISARM, nan) == DENIED
    assert air.long(mav.MAV_CMD_GUIDED_CHANGE_SPEED, nan, 20) == DENIED
    assert air.long(mav.MAV_CMD_GUIDED_CHANGE_SPEED, 0, nan) == FAILED
    assert air.long(mav.MAV_CMD_GUIDED_CHANGE_HEADING, nan, 90, 5) == DENIED
    assert air.long(mav.MAV_CMD_GUIDED_CHANGE_HEADING, 0, nan, 5) == DENIED
    assert air.long(mav.MAV_CMD_SET_MESSAGE_INTERVAL, nan, 1e5) == FAILED
    assert air.int_(mav.MAV_CMD_GUIDED_CHANGE_ALTITUDE, z=nan) == DENIED
    air.mav.set_attitude_target_send(0, air.sysid, 1, 198, [nan, 0, 0, 0], 0, 0, 0, 0)
    air.mav.set_attitude_target_send(0, air.sysid, 1, 198, [0, 0, 0, 0], 0, 0, 0, 0)
    air.pump(1.0)
    assert air.mode() == GUIDED and air.w.error is None
    ack = air.last("COMMAND_ACK")
    assert (ack.target_system, ack.target_component) == (255, 191)  # addressed to the sender


def test_set_message_interval_changes_a_stream(air: Link) -> None:
    msg_id = mav.MAVLINK_MSG_ID_ATTITUDE
    assert air.long(mav.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 25_000) == A  # 40 Hz
    n = sum(1 for m in air.pump(2.0) if m.get_type() == "ATTITUDE")
    assert 70 <= n <= 82
    assert air.long(mav.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, -1) == A  # off
    air.pump(0.2)
    assert not [m for m in air.pump(1.0) if m.get_type() == "ATTITUDE"]
    assert air.long(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == A
    assert air.last("AUTOPILOT_VERSION").capabilities & mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2


def test_boot_mode_reset_quirk() -> None:
    with World([_cfg(boot_delay_s=6.0, boot_mode_reset_s=4.0)], speedup=None) as w:
        link = Link(w)
        link.pump(1.0)
        assert link.set_mode(LOITER) == A
        link.pump(1.5)
        assert link.mode() == LOITER
        link.pump(3.0)
        assert link.mode() == MANUAL  # replaced when the boot finished
        assert link.set_mode(LOITER) == A
        link.pump(2.0)
        assert link.mode() == LOITER  # after it, modes stick
        link.close()
