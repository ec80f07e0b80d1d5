"""MavlinkLink against a scripted pymavlink autopilot over real UDP/TCP on 127.0.0.1."""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Iterator
from typing import Any

import pytest
from pymavlink import mavutil

from companion.clock import ManualClock
from companion.mavlink_link import (
    COMPANION_COMPONENT,
    LinkConfigError,
    MavlinkLink,
    parse_connection,
)
from tests._companion_peer import ORIGIN, ScriptedAutopilot, free_tcp_port, free_udp_port

mav = mavutil.mavlink


@pytest.mark.parametrize(
    ("text", "kind", "dev"),
    [
        ("udpin:127.0.0.1:14550", "udpin", "udpin:127.0.0.1:14550"),
        ("udp:0.0.0.0:14550", "udpin", "udpin:0.0.0.0:14550"),
        ("udpin://127.0.0.1:14540", "udpin", "udpin:127.0.0.1:14540"),
        ("udpout:127.0.0.1:14550", "udpout", "udpout:127.0.0.1:14550"),
        ("tcp:127.0.0.1:5760", "tcp", "tcp:127.0.0.1:5760"),
        ("tcpout://127.0.0.1:5760", "tcp", "tcp:127.0.0.1:5760"),
        ("tcpin:127.0.0.1:5760", "tcpin", "tcpin:127.0.0.1:5760"),
        ("/dev/ttyAMA0,921600", "serial", "/dev/ttyAMA0"),
        ("serial:///dev/ttyUSB0:57600", "serial", "/dev/ttyUSB0"),
    ],
)
def test_connection_strings(text, kind, dev):
    spec = parse_connection(text)
    assert spec.kind == kind
    assert spec.pymavlink_device() == dev


@pytest.mark.parametrize(
    ("text", "why"),
    [
        ("", "empty"),
        ("udpin:127.0.0.1", "HOST:PORT"),
        ("udpin:127.0.0.1:0", "not in 1..65535"),
        ("udpin:127.0.0.1:99999", "not in 1..65535"),
        ("udpin:127.0.0.1:abc", "not a number"),
        ("http://127.0.0.1:80", "unknown scheme"),
        ("/dev/ttyAMA0,12345", "standard rate"),
        ("/dev/ttyAMA0,fast", "not a number"),
    ],
)
def test_bad_connection_strings(text, why):
    with pytest.raises(LinkConfigError, match=why):
        parse_connection(text)


@contextlib.contextmanager
def _linked(t0_s: float, **kw: Any) -> Iterator[tuple[ScriptedAutopilot, MavlinkLink, ManualClock]]:
    """A scripted autopilot and a MavlinkLink to it over UDP, both clocks one ManualClock."""
    port = free_udp_port()
    clock = ManualClock(t0_s)
    with ScriptedAutopilot(port) as peer, MavlinkLink(
        parse_connection(f"udpout:127.0.0.1:{port}"), clock=clock, origin=ORIGIN,
        silence_clock=clock, **kw,
    ) as link:
        peer.wait_connected()
        yield peer, link, clock


def _pump_until(link: MavlinkLink, peer: ScriptedAutopilot, cond, n: int = 40) -> bool:
    for _ in range(n):
        peer.send_telemetry()
        peer.poll(0.02)
        link.pump(blocking_s=0.02)
        if cond():
            return True
    return False


def test_heartbeat_autopilot_kind_and_state_in_local_frame():
    with _linked(10.0) as (peer, link, clock):
        hb = peer.of_type("HEARTBEAT")[0]
        assert hb.type == mav.MAV_TYPE_ONBOARD_CONTROLLER
        assert hb.get_srcComponent() == COMPANION_COMPONENT
        peer.st.x_m, peer.st.y_m, peer.st.z_m = 120.0, -40.0, 85.0
        peer.st.vx_m_s, peer.st.vy_m_s = 0.0, 18.0  # flying north
        assert _pump_until(link, peer, lambda: link.state() is not None)
        s = link.state()
        assert link.autopilot == "ardupilot"
        assert s.mode == "GUIDED" and s.armed
        assert s.x_m == pytest.approx(120.0, abs=0.05)
        assert s.y_m == pytest.approx(-40.0, abs=0.05)
        assert s.z_m == pytest.approx(85.0, abs=0.01)
        assert s.chi_rad == pytest.approx(math.pi / 2, abs=1e-3)  # north = +90 deg from east
        assert s.airspeed_m_s == pytest.approx(20.0)
        assert not link.silent()
        clock.advance(3.5)  # no heartbeat for longer than the timeout on the silence clock
        assert link.silent()
        assert link.state() is None  # stale state is never handed out


def test_link_liveness_is_any_message_from_our_autopilot_not_only_heartbeats():
    """On a lossy radio three 1 Hz heartbeats in a row go missing far more often than all
    telemetry: telemetry alone keeps the link alive; a stranger's traffic does not."""
    with _linked(0.0) as (peer, link, clock):
        assert _pump_until(link, peer, lambda: link.state() is not None)
        for _ in range(10):  # 5 s of telemetry without a single heartbeat
            clock.advance(0.5)
            peer.send_telemetry(heartbeat=False)
            for _ in range(50):
                peer.poll(0.01)
                link.pump(blocking_s=0.02)
                if link.rx_age_s() == 0.0:
                    break
            assert link.rx_age_s() == 0.0, "telemetry did not arrive"
        assert link.heartbeat_age_s() > link.timeout_s
        assert not link.silent()
        assert link.state() is not None
        clock.advance(link.timeout_s + 0.5)  # then nothing at all
        assert link.silent() and link.state() is None


def test_no_heartbeat_ever_is_silent_even_with_telemetry():
    with _linked(0.0) as (peer, link, _clock):
        for _ in range(20):
            peer.send_telemetry(heartbeat=False)
            peer.poll(0.02)
            link.pump(blocking_s=0.02)
        assert link.silent() and not link.autopilot and link.state() is None


def test_px4_told_apart_by_heartbeat_and_mode_decoded():
    with _linked(0.0) as (peer, link, _clock):
        peer.st.autopilot = mav.MAV_AUTOPILOT_PX4
        peer.st.custom_mode = (4 << 16) | (3 << 24)
        assert _pump_until(link, peer, lambda: link.state() is not None)
        assert link.autopilot == "px4"
        assert link.state().mode == "AUTO.LOITER"
        peer.st.custom_mode = 6 << 16
        assert _pump_until(link, peer, lambda: link.state().mode == "OFFBOARD")


def test_garbage_nan_out_of_range_and_other_systems_are_counted_and_dropped():
    with _linked(0.0) as (peer, link, _clock):
        assert _pump_until(link, peer, lambda: link.state() is not None)
        good = link.state()
        m = peer.mav
        m.attitude_send(2000, float("nan"), 0.0, 0.0, 0.0, 0.0, 0.0)
        m.attitude_send(2000, 0.1, 3.0, 0.0, 0.0, 0.0, 0.0)  # pitch 3 rad: impossible
        m.vfr_hud_send(float("inf"), 20.0, 90, 50, 100.0, 0.0)
        m.vfr_hud_send(400.0, 20.0, 90, 50, 100.0, 0.0)
        m.global_position_int_send(2000, 0, 0, 0, 0, 0, 0, 0, 0)  # no fix
        m.global_position_int_send(2000, 950_000_000, 0, 0, 0, 0, 0, 0, 0)
        m.global_position_int_send(2000, 600_000_000, 44_000_000, 0, 0, 0, 0, 0, 0)  # 900 km off
        peer._conn.write(b"\xfd\x09\x00\x00\x00\x01\x01\x00\x00\x00garbage-bytes-here")
        other = mavutil.mavlink.MAVLink(peer._conn, srcSystem=42, srcComponent=1)
        other.heartbeat_send(mav.MAV_TYPE_FIXED_WING, mav.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 0)
        other.global_position_int_send(2000, 0, 0, 0, 0, 0, 0, 0, 0)
        time.sleep(0.05)
        for _ in range(5):
            link.pump(blocking_s=0.02)
        c = link.counters
        assert c.get("nan", 0) >= 2
        assert c.get("out_of_range", 0) >= 4
        assert c.get("no_fix", 0) == 1
        assert c.get("unknown_system", 0) >= 2
        assert c.get("bad_data", 0) + c.get("garbage", 0) >= 1
        s = link.state()
        assert s is not None and s.x_m == pytest.approx(good.x_m, abs=1.0)  # nothing leaked in


def test_commands_are_acked_and_statustext_and_named_values_arrive():
    with _linked(5.0) as (peer, link, _clock):
        assert _pump_until(link, peer, lambda: link.state() is not None)
        peer.st.ack_results[mav.MAV_CMD_GUIDED_CHANGE_SPEED] = mav.MAV_RESULT_FAILED
        link.command_int(mav.MAV_CMD_GUIDED_CHANGE_SPEED, mav.MAV_FRAME_GLOBAL, 0, 45.0)
        link.statustext(4, "relay uav1: " + "x" * 70)  # longer than one STATUSTEXT
        link.named_value_float("orb_err", 3.5)
        link.named_value_float("bad", float("nan"))  # never sent
        peer.poll(0.3)
        assert _pump_until(link, peer, lambda: link.ack(mav.MAV_CMD_GUIDED_CHANGE_SPEED) is not None)
        assert link.ack(mav.MAV_CMD_GUIDED_CHANGE_SPEED).result == mav.MAV_RESULT_FAILED
        cmd = peer.of_type("COMMAND_INT")[0]
        assert cmd.target_system == 1 and cmd.target_component == 1 and cmd.param2 == 45.0
        assert len(peer.of_type("STATUSTEXT")) == 2
        nvf = peer.of_type("NAMED_VALUE_FLOAT")
        assert [n.name for n in nvf] == ["orb_err"] and nvf[0].value == pytest.approx(3.5)


def test_tlog_records_both_directions(tmp_path):
    tlog = tmp_path / "flight.tlog"
    with _linked(0.0, tlog_path=tlog) as (peer, link, _clock):
        assert _pump_until(link, peer, lambda: link.state() is not None)
    log = mavutil.mavlink_connection(str(tlog))
    kinds = set()
    while (msg := log.recv_match()) is not None:
        kinds.add((msg.get_type(), msg.get_srcComponent()))
    assert ("HEARTBEAT", COMPANION_COMPONENT) in kinds  # sent
    assert ("GLOBAL_POSITION_INT", 1) in kinds  # received


def test_reconnects_after_silence_over_tcp_and_never_raises():
    port = free_tcp_port()
    clock = ManualClock(0.0)
    spec = parse_connection(f"tcpin:127.0.0.1:{port}")
    with MavlinkLink(spec, clock=clock, origin=ORIGIN, silence_clock=clock,
                     reconnect_s=1.0) as link:
        peer = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=1,
                                          source_component=1)
        for _ in range(40):
            peer.mav.heartbeat_send(mav.MAV_TYPE_FIXED_WING, mav.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                    0, 15, 0)
            link.pump(blocking_s=0.02)
            if link.autopilot:
                break
        assert link.autopilot == "ardupilot" and not link.silent()
        peer.close()
        clock.advance(4.0)
        assert link.silent()
        link.keepalive()  # reopens the listening port
        assert link.reconnects == 1
        peer = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=1,
                                          source_component=1)
        for _ in range(60):
            peer.mav.heartbeat_send(mav.MAV_TYPE_FIXED_WING, mav.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                    0, 15, 0)
            link.pump(blocking_s=0.02)
            if not link.silent():
                break
        assert not link.silent()
        peer.close()


def test_reconnect_to_a_dead_tcp_server_is_counted_not_raised():
    port = free_tcp_port()  # nobody listens there
    clock = ManualClock(0.0)
    link = MavlinkLink(parse_connection(f"tcp:127.0.0.1:{port}"), clock=clock, origin=ORIGIN,
                       silence_clock=clock, reconnect_s=1.0)
    link.reconnect()
    assert link.open_errors == 1 and link.counters.get("open_error") == 1
    assert link.state() is None and link.silent()
    assert link.send_heartbeat() is False
    link.close()


def test_after_a_silence_only_a_heartbeat_brings_the_link_back():
    with _linked(0.0) as (peer, link, clock):
        assert _pump_until(link, peer, lambda: link.state() is not None)
        clock.advance(link.timeout_s + 1.0)  # an outage (or a jump of the telemetry clock)
        assert link.silent()
        for _ in range(10):  # telemetry resumes, but no heartbeat yet
            peer.send_telemetry(heartbeat=False)
            peer.poll(0.02)
            link.pump(blocking_s=0.02)
        assert link.silent() and link.state() is None
        assert _pump_until(link, peer, lambda: not link.silent())  # with heartbeats
        assert link.state() is not None
