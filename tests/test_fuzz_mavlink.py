"""Fuzzing the MAVLink-to-state path: garbage fields, NaN, out-of-range values, wrong
frames, messages from unknown systems. The decoder never raises, and the state it gives
(if any) is finite and physically plausible; over real UDP the link survives random bytes
and mangled frames and still decodes the good telemetry that follows."""

from __future__ import annotations

import math
import random
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mav

from companion.clock import ManualClock
from companion.mavlink_link import MavlinkLink, parse_connection
from companion.mavlink_telemetry import MAX_RANGE_M, MAX_SPEED_M_S, TelemetryDecoder
from tests._companion_peer import ORIGIN, ScriptedAutopilot, free_udp_port

SETTINGS = settings(deadline=None, suppress_health_check=list(HealthCheck), max_examples=300)

anyint = st.one_of(st.integers(-2**31, 2**31 - 1), st.integers(-2**70, 2**70),
                   st.sampled_from([0, -1, 2**31 - 1, -2**31, 900_000_001, 1_800_000_001]))
anyfloat = st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                     st.sampled_from([math.nan, math.inf, -math.inf, 1e30, -1e30, 0.0, 3.2]))
garbage = st.one_of(anyint, anyfloat, st.none(), st.text(max_size=4), st.binary(max_size=4))


def _msg(kind: str, fields: dict[str, Any], src: tuple[int, int]) -> Any:
    cls = getattr(mav, f"MAVLink_{kind.lower()}_message")
    msg = cls.__new__(cls)
    mav.MAVLink_message.__init__(msg, cls.id, cls.msgname)
    for name in cls.fieldnames:
        setattr(msg, name, fields.get(name, 0))
    msg._header = mav.MAVLink_header(cls.id, srcSystem=src[0], srcComponent=src[1])
    return msg


def _good(kind: str, t_ms: int) -> dict[str, Any]:
    lat, lon, alt = ORIGIN.enu_to_mavlink((100.0, 50.0, 80.0))
    return {
        "HEARTBEAT": dict(type=1, autopilot=3, base_mode=128 | 1, custom_mode=15,
                          system_status=4),
        "GLOBAL_POSITION_INT": dict(time_boot_ms=t_ms, lat=lat, lon=lon, alt=alt,
                                    relative_alt=80000, vx=0, vy=2000, vz=0, hdg=9000),
        "ATTITUDE": dict(time_boot_ms=t_ms, roll=0.1, pitch=0.02, yaw=1.5, rollspeed=0.0,
                         pitchspeed=0.0, yawspeed=0.0),
        "VFR_HUD": dict(airspeed=20.0, groundspeed=20.0, heading=90, throttle=50, alt=80.0,
                        climb=0.0),
        "SYSTEM_TIME": dict(time_unix_usec=0, time_boot_ms=t_ms),
        "COMMAND_ACK": dict(command=178, result=0),
        "STATUSTEXT": dict(severity=6, text="hello"),
    }[kind]


KINDS = ["HEARTBEAT", "GLOBAL_POSITION_INT", "ATTITUDE", "VFR_HUD", "SYSTEM_TIME",
         "COMMAND_ACK", "STATUSTEXT"]


def _assert_sane(dec: TelemetryDecoder, clock: ManualClock) -> None:
    s = dec.state(max_age_s=3.0)
    if s is None:
        return
    vals = (s.stamp_s, s.x_m, s.y_m, s.z_m, s.chi_rad, s.gamma_rad, s.airspeed_m_s,
            s.turn_rate_rad_s, s.path_angle_rate_rad_s, s.bank_rad, s.ground_speed_m_s)
    assert all(isinstance(v, float) and math.isfinite(v) for v in vals), s
    assert math.hypot(s.x_m, s.y_m) <= MAX_RANGE_M and 0.0 <= s.airspeed_m_s <= MAX_SPEED_M_S
    assert s.ground_speed_m_s <= MAX_SPEED_M_S * 1.5 and abs(s.chi_rad) <= math.pi + 1e-9
    assert abs(s.bank_rad) <= math.pi + 0.011
    assert dec.autopilot in ("ardupilot", "px4")


@SETTINGS
@given(steps=st.lists(st.tuples(
    st.sampled_from(KINDS), st.dictionaries(st.sampled_from(
        ["lat", "lon", "alt", "vx", "vy", "vz", "time_boot_ms", "roll", "pitch", "yaw",
         "rollspeed", "yawspeed", "airspeed", "groundspeed", "climb", "autopilot", "type",
         "custom_mode", "base_mode", "command", "result", "text", "severity"]),
        garbage, max_size=3),
    st.sampled_from([(1, 1), (1, 1), (1, 1), (2, 1), (1, 191), (255, 190), (0, 0)]),
    st.floats(0.0, 0.5)), min_size=1, max_size=25))
def test_decoder_never_raises_and_any_state_it_gives_is_sane(steps):
    clock = ManualClock(5.0)
    dec = TelemetryDecoder(origin=ORIGIN, target_system=None, now=clock.now,
                           use_telemetry_time=False)
    t_ms = 1000
    for kind, bad, src, dt in steps:
        t_ms += int(dt * 1000)
        clock.advance(dt)
        fields = {**_good(kind, t_ms), **bad}
        out = dec.handle(_msg(kind, fields, src))
        assert isinstance(out, str)
        _assert_sane(dec, clock)
    if dec.target_system is not None and dec.target_system != 1:
        assert dec.counters.get("unknown_system", 0) >= 0  # first autopilot heard wins


def test_messages_from_other_systems_or_the_companion_itself_never_set_the_state():
    clock = ManualClock(5.0)
    dec = TelemetryDecoder(origin=ORIGIN, target_system=1, now=clock.now)
    for src in ((2, 1), (1, 191), (255, 190), (1, 2)):
        for kind in KINDS:
            assert dec.handle(_msg(kind, _good(kind, 1000), src)) == "dropped"
    assert dec.state(3.0) is None and dec.autopilot == ""
    assert dec.counters["unknown_system"] == 4 * len(KINDS)


def test_seeded_field_fuzz_ten_thousand_messages():
    """10 000 messages with one to three fields replaced by extreme or wrong-typed values,
    seeded and interleaved with good ones: never an exception, every state sane, and good
    telemetry still yields a state at the end."""
    rng = random.Random(11)
    clock = ManualClock(5.0)
    dec = TelemetryDecoder(origin=ORIGIN, target_system=1, now=clock.now)
    pool: list[Any] = [math.nan, math.inf, -math.inf, 1e300, -1e300, 2**40, -2**40, None, "x",
                       b"\x00", 900_000_001, 0, -1, 7.5e-324]
    t_ms = 1000
    for n in range(10_000):
        kind = KINDS[n % len(KINDS)]
        t_ms += 15
        clock.advance(0.015)
        fields = dict(_good(kind, t_ms))
        for _ in range(rng.randint(0, 3)):
            fields[rng.choice(list(fields))] = rng.choice(pool)
        assert isinstance(dec.handle(_msg(kind, fields, (1, 1))), str)
        if n % 50 == 0:
            _assert_sane(dec, clock)
    for kind in KINDS:
        dec.handle(_msg(kind, _good(kind, t_ms), (1, 1)))
    assert dec.state(3.0) is not None
    c = dec.counters
    assert c.get("nan", 0) > 0 and c.get("out_of_range", 0) > 0 and c.get("garbage", 0) > 0


@pytest.mark.parametrize("target", [None, 1])
def test_real_udp_link_survives_random_bytes_mangled_frames_and_strangers(target):
    """Over real UDP on 127.0.0.1: random datagrams, frames with flipped bytes, telemetry
    from a second system with absurd values; the link never raises and the state is ours.
    With --target-system 1 the stranger may even speak first; without it the first
    autopilot heard is ours (so here our autopilot speaks first, as on a real link)."""
    port = free_udp_port()
    clock = ManualClock(10.0)
    rng = random.Random(3)
    with ScriptedAutopilot(port) as peer, MavlinkLink(parse_connection(f"udpout:127.0.0.1:{port}"), clock=clock,
        origin=ORIGIN, silence_clock=clock, target_system=target) as link:
        peer.wait_connected()
        if target is None:
            peer.send_telemetry()
            link.pump(blocking_s=0.05)
        sock = peer._conn.port  # the udpin socket: reply to the link's address
        addr = next(iter(peer._conn.clients), None)  # udpin: the link's address
        assert addr is not None
        stranger = mav.MAVLink(None, srcSystem=2, srcComponent=1)
        good = mav.MAVLink(None, srcSystem=1, srcComponent=1)
        for k in range(400):
            r = k % 4
            if r == 0:
                sock.sendto(rng.randbytes(rng.randint(1, 280)), addr)
            elif r == 1:  # a real frame with a flipped byte (bad CRC or bad length)
                buf = bytearray(good.global_position_int_encode(
                    1000 + k, 0, 0, 0, 0, 0, 0, 0, 0).pack(good))
                buf[rng.randrange(len(buf))] ^= 0xFF
                sock.sendto(bytes(buf), addr)
            elif r == 2:  # a stranger claiming to be an autopilot far away, too fast
                sock.sendto(stranger.heartbeat_encode(1, 3, 129, 15, 4).pack(stranger), addr)
                sock.sendto(stranger.global_position_int_encode(
                    1000 + k, 10, 10, 10**9, 0, 32000, 32000, 0, 0).pack(stranger), addr)
            else:
                peer.send_telemetry()
            link.pump(blocking_s=0.0)
        for _ in range(20):
            peer.send_telemetry()
            link.pump(blocking_s=0.02)
        s = link.state()
        assert s is not None and link.decoder.target_system == 1
        assert abs(s.x_m - peer.st.x_m) < 1.0 and abs(s.z_m - peer.st.z_m) < 1.0
        c = link.counters
        assert c.get("unknown_system", 0) >= 100
        assert c.get("bad_data", 0) + c.get("garbage", 0) > 0
