"""MAVLink2 signing: the key file (permissions, formats, MAVProxy passphrase compatibility),
the emulator refusing unsigned and wrongly signed commands when signing is on, the
companion's link signing what it sends and refusing unsigned telemetry, and the CLI
options. Everything over real pymavlink on 127.0.0.1."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Any

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav

from companion.cli import main as companion_main
from companion.clock import ManualClock
from companion.mavlink_link import MavlinkLink, parse_connection
from companion.signing import (
    SigningConfig,
    SigningError,
    enable_signing,
    key_from_passphrase,
    load_key_file,
    load_signing,
    parse_key,
)
from sim.autopilot.core import VehicleConfig
from sim.world import World
from tests._companion_peer import ORIGIN, ScriptedAutopilot, free_udp_port, make_table

KEY = bytes(range(32))
OTHER = bytes(range(1, 33))
GUIDED = 15


def _keyfile(tmp_path: Path, content: bytes, mode: int = 0o600, name: str = "k") -> Path:
    p = tmp_path / name
    p.write_bytes(content)
    os.chmod(p, mode)
    return p


# --- the key file ---------------------------------------------------------------------------
@pytest.mark.parametrize("mode", [0o644, 0o604, 0o640, 0o660, 0o666, 0o620])
def test_key_file_readable_or_writable_by_others_is_refused(tmp_path, mode):
    p = _keyfile(tmp_path, KEY.hex().encode(), mode)
    with pytest.raises(SigningError, match=f"mode {mode:04o}.*chmod 600"):
        load_key_file(p)


@pytest.mark.parametrize("mode", [0o600, 0o400])
def test_owner_only_key_file_formats(tmp_path, mode):
    assert load_key_file(_keyfile(tmp_path, KEY.hex().encode() + b"\n", mode, "hex")) == KEY
    assert load_key_file(_keyfile(tmp_path, KEY, mode, "raw")) == KEY
    # MAVProxy's "signing setup <passphrase>" key: SHA-256 of the passphrase
    pas = load_key_file(_keyfile(tmp_path, b"correct horse battery\n", mode, "pass"))
    assert pas == hashlib.sha256(b"correct horse battery").digest() == \
        key_from_passphrase("correct horse battery")


@pytest.mark.parametrize(("content", "msg"), [
    (b"", "empty"), (b"short", "too short"), (b"\xff\xfe\x00" * 5, "neither 32 raw bytes"),
    (b"line one\nline two\n", "neither 32 raw bytes"),
])
def test_bad_key_contents_are_clear_errors(tmp_path, content, msg):
    with pytest.raises(SigningError, match=msg):
        load_key_file(_keyfile(tmp_path, content))


def test_missing_key_file_and_not_a_file(tmp_path):
    with pytest.raises(SigningError, match="cannot read"):
        load_key_file(tmp_path / "nope")
    d = tmp_path / "dir"
    d.mkdir(mode=0o700)
    with pytest.raises(SigningError, match="regular file"):
        load_key_file(d)
    with pytest.raises(SigningError, match="32 bytes"):
        SigningConfig(b"123")
    assert "000102" not in repr(SigningConfig(KEY))  # the key is never printed
    assert parse_key(KEY.hex().upper().encode()) == KEY


# --- the emulator with signing on -----------------------------------------------------------
def _world() -> World:
    cfg = VehicleConfig(udp_port=0, tcp_port=-1, boot_delay_s=0.0, start="air")
    return World([cfg], speedup=None, signing_key=KEY)


def _client(port: int, key: bytes | None) -> Any:
    c = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255,
                                   source_component=191, dialect="ardupilotmega")
    if key is not None:
        enable_signing(c, SigningConfig(key))
    else:
        enable_signing(c, SigningConfig(OTHER))  # MAVLink2 framing, then stop signing
        c.mav.signing.secret_key = None
        c.mav.signing.sign_outgoing = False
    return c


def _exchange(w: World, c: Any, send: Any, sim_s: float = 1.0) -> list[Any]:
    got: list[Any] = []
    c.mav.heartbeat_send(mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    send(c)
    end = w.t_s + sim_s
    while w.t_s < end:
        w.step()
        while (m := c.recv_match(blocking=False)) is not None:
            if m.get_type() != "BAD_DATA":
                got.append(m)
    return got


def _set_mode(mode: int) -> Any:
    return lambda c: c.mav.command_long_send(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, mode,
                                             0, 0, 0, 0, 0)


@pytest.mark.parametrize("key", [None, OTHER], ids=["unsigned", "wrong-key"])
def test_emulator_refuses_unsigned_and_wrongly_signed_commands(key):
    with _world() as w:
        sv = w.vehicles[0]
        c = _client(sv.udp_port, key)
        try:
            mode0 = sv.vehicle.p.heartbeat(sv.vehicle)[3]
            got = _exchange(w, c, _set_mode(11))  # RTL
            assert not [m for m in got if m.get_type() == "COMMAND_ACK"]
            assert sv.vehicle.p.heartbeat(sv.vehicle)[3] == mode0  # nothing changed
            assert sv.endpoint.refused_signature >= 2  # the heartbeat and the command
            assert not [m for m in got if m.get_type() == "HEARTBEAT"]  # no reply address
        finally:
            c.close()


def test_emulator_accepts_correctly_signed_commands_and_signs_its_replies():
    with _world() as w:
        sv = w.vehicles[0]
        c = _client(sv.udp_port, KEY)
        try:
            got = _exchange(w, c, _set_mode(11))
            acks = [m for m in got if m.get_type() == "COMMAND_ACK"]
            assert acks and acks[0].result == mav.MAV_RESULT_ACCEPTED
            assert sv.vehicle.p.heartbeat(sv.vehicle)[3] == 11
            assert sv.endpoint.refused_signature == 0
            assert c.mav.signing.goodsig_count > 0 and c.mav.signing.badsig_count == 0
        finally:
            c.close()


# --- the companion's link -------------------------------------------------------------------
def test_companion_link_signed_against_the_signing_emulator():
    """The real MavlinkLink with the key: telemetry checked and a state decoded, its
    commands accepted by the emulator (which refuses anything unsigned)."""
    with _world() as w:
        sv = w.vehicles[0]
        clock = ManualClock(0.0)
        with MavlinkLink(parse_connection(f"udpout:127.0.0.1:{sv.udp_port}"), clock=clock,
                         origin=ORIGIN, silence_clock=clock,
                         signing=SigningConfig(KEY)) as link:
            for _ in range(120):
                w.step()
                clock.advance(1 / 60)
                link.pump()
            assert link.autopilot == "ardupilot" and link.state() is not None
            link.command_long(mav.MAV_CMD_DO_SET_MODE, 1, 11)
            for _ in range(30):
                w.step()
                link.pump()
            ack = link.ack(mav.MAV_CMD_DO_SET_MODE)
            assert ack is not None and ack.result == mav.MAV_RESULT_ACCEPTED
            assert sv.endpoint.refused_signature == 0
            c = link.counters
            assert c["sig_good"] > 10 and c["sig_bad"] == 0


@pytest.mark.parametrize("allow", [False, True])
def test_companion_refuses_unsigned_telemetry_when_configured(allow):
    port = free_udp_port()
    clock = ManualClock(10.0)
    with ScriptedAutopilot(port) as peer, MavlinkLink(
            parse_connection(f"udpout:127.0.0.1:{port}"), clock=clock, origin=ORIGIN,
            silence_clock=clock, signing=SigningConfig(KEY, require_signed=not allow)) as link:
        peer.wait_connected()
        first = peer.received[0]
        assert first.get_type() == "HEARTBEAT"  # and signed: MAVLink2 with the signed flag
        assert first._header.incompat_flags & mav.MAVLINK_IFLAG_SIGNED
        for _ in range(15):
            peer.send_telemetry()
            link.pump(blocking_s=0.02)
        if allow:
            assert link.state() is not None
        else:
            assert link.state() is None and link.autopilot == ""
            assert link.counters["bad_signature"] > 0 and link.counters["sig_rejected"] > 0


# --- the CLIs --------------------------------------------------------------------------------
def test_run_command_refuses_a_world_readable_key(tmp_path, capsys):
    table = make_table(tmp_path / "o.table")
    key = _keyfile(tmp_path, KEY.hex().encode(), 0o644)
    rc = companion_main(["run", "--table", str(table), "--mavlink", "udpout:127.0.0.1:9",
                         "--uav-id", "uav1", "--wait-autopilot", "0.2",
                         "--signing-key", str(key)])
    assert rc == 2 and "chmod 600" in capsys.readouterr().err
    assert load_signing(_keyfile(tmp_path, KEY.hex().encode(), 0o600, "ok")).key == KEY


def test_vehicle_command_refuses_a_world_readable_key(tmp_path, capsys):
    from sim.cli import main as sim_main

    key = _keyfile(tmp_path, KEY.hex().encode(), 0o644)
    rc = sim_main(["vehicle", "--udp-port", "0", "--tcp-port", "0", "--signing-key", str(key),
                   "--duration", "0.1", "--quiet"])
    assert rc == 2 and "chmod 600" in capsys.readouterr().err
