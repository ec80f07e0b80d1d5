"""`relay-companion preflight --signing-key FILE` against an autopilot that requires MAVLink2
signing: the SITL emulator with signing on (sim.world.World(signing_key=...), real JSBSim,
real pymavlink over UDP on 127.0.0.1) passes the autopilot checks with the right key and
fails them, with the reason in the verdict line, without a key or with a wrong one. The
stand-in autopilot (answers whoever sent last, signing with its own key) shows the verdicts
that need the autopilot's replies to reach the probe: a wrong key, an unsigned autopilot,
an autopilot that signs while preflight does not. The key file follows `run`'s rules."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest

from companion.cli import main
from companion.preflight import FAIL, PASS, check_autopilot
from companion.signing import SigningConfig, enable_signing
from sim.autopilot.core import VehicleConfig
from sim.world import World
from tests.deploy_support import StandInAutopilot
from tests.test_preflight_cmd import ALL_PASS, preflight

KEY = bytes(range(32))
OTHER = bytes(range(1, 33))
FIT = {"ROLL_LIMIT_DEG": 55.0}  # the envelope banks to 50 deg (see test_preflight_emulator)


def _keyfile(tmp_path: Path, key: bytes, name: str, mode: int = 0o600) -> Path:
    p = tmp_path / name
    p.write_text(key.hex() + "\n")
    os.chmod(p, mode)
    return p


@pytest.fixture(scope="module")
def keys(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("keys")
    return {"right": _keyfile(d, KEY, "right.key"), "wrong": _keyfile(d, OTHER, "wrong.key"),
            "open": _keyfile(d, KEY, "open.key", 0o644)}


@pytest.fixture(scope="module")
def signed_emulator() -> Iterator[str]:
    cfg = VehicleConfig(personality="ardupilot", udp_port=0, tcp_port=-1, boot_delay_s=0.0,
                        params=dict(FIT))
    with World([cfg], speedup=1.0, signing_key=KEY) as w:
        w.start()
        yield f"udpout:127.0.0.1:{w.vehicles[0].udp_port}"
        assert w.error is None, w.error


def _autopilot_line(out: str) -> str:
    return next(line for line in out.splitlines()
                if line.startswith("[") and line[7:].split()[0] == "autopilot")


def test_right_key_passes_against_the_signing_emulator(capsys, signed_emulator, keys,
                                                       good_table, zenoh_peer):
    rc, v, out = preflight(capsys, table=good_table, mavlink=signed_emulator, connect=zenoh_peer,
                           extra=("--signing-key", str(keys["right"])))
    assert rc == 0 and v == ALL_PASS, out
    line = _autopilot_line(out)
    assert "ArduPilot fixed-wing system 1, firmware 4.6.0" in line
    assert "ROLL_LIMIT_DEG 55 deg; MAVLink2 signed (" in line and " 0 refused)" in line
    assert "FIT TO FLY" in out


def test_no_key_fails_with_a_clear_verdict(capsys, signed_emulator, good_table, zenoh_peer):
    rc, v, out = preflight(capsys, table=good_table, mavlink=signed_emulator, connect=zenoh_peer)
    assert rc == 1 and v == {**ALL_PASS, "autopilot": "FAIL"}, out
    line = _autopilot_line(out)
    assert line.startswith("[FAIL] autopilot  no autopilot heartbeat on ")
    assert "if the autopilot requires MAVLink2 signing, give --signing-key FILE" in line
    assert "NOT FIT TO FLY: 1 of 6 checks did not pass (autopilot)" in out


def test_wrong_key_fails_with_a_clear_verdict(capsys, signed_emulator, keys, good_table,
                                              zenoh_peer):
    rc, v, out = preflight(capsys, table=good_table, mavlink=signed_emulator, connect=zenoh_peer,
                           extra=("--signing-key", str(keys["wrong"])))
    assert rc == 1 and v == {**ALL_PASS, "autopilot": "FAIL"}, out
    line = _autopilot_line(out)
    # over UDP the emulator ignores a wrongly signed sender and never answers it
    assert f"a signing key it does not hold: the probe signs with {keys['wrong']}" in line


def test_key_file_rules_are_runs(capsys, signed_emulator, keys, good_table, zenoh_peer, params):
    rc, v, out = preflight(capsys, table=good_table, mavlink=signed_emulator, connect=zenoh_peer,
                           extra=("--signing-key", str(keys["open"])))
    assert rc == 1 and v == {**ALL_PASS, "autopilot": "FAIL"}, out
    assert "signing key unusable: " in out and "mode 0644" in out
    assert f"Fix with: chmod 600 {keys['open']}" in out
    c = check_autopilot(signed_emulator, params, "ardupilot", 1.0,
                        signing_key=keys["right"].parent / "missing.key")
    assert c.verdict == FAIL and "cannot read the signing key file" in c.detail
    assert main(["preflight", "--params", "x", "--table", "y", "--mavlink", "z",
                 "--signing-allow-unsigned"]) == 2
    assert "--signing-allow-unsigned needs --signing-key FILE" in capsys.readouterr().err


def test_signing_key_from_the_environment(monkeypatch, capsys, signed_emulator, keys,
                                          good_table, zenoh_peer):
    monkeypatch.setenv("RELAY_SIGNING_KEY", str(keys["right"]))
    rc, v, out = preflight(capsys, table=good_table, mavlink=signed_emulator, connect=zenoh_peer)
    assert rc == 0 and v == ALL_PASS, out


# --- verdicts that need the autopilot's replies to reach the probe (the stand-in answers
# whoever sent last, whatever it thought of the message) ---------------------------------------
def test_wrong_key_named_when_the_replies_arrive(params, keys):
    with StandInAutopilot() as ap:
        enable_signing(ap.conn, SigningConfig(OTHER))
        c = check_autopilot(ap.url, params, "ardupilot", 1.5, signing_key=keys["right"])
    assert c.verdict == FAIL, c
    assert "failed the signature check: the key in" in c.detail
    assert "is not the autopilot's (wrong --signing-key)" in c.detail
    assert c.data["signing"] and c.data["sig_bad"] > 0


def test_unsigned_autopilot_with_a_key(params, keys):
    with StandInAutopilot() as ap:  # signing off on the autopilot
        c = check_autopilot(ap.url, params, "ardupilot", 1.5, signing_key=keys["right"])
        assert c.verdict == FAIL, c
        assert "unsigned messages from it refused: the autopilot does not sign" in c.detail
        c = check_autopilot(ap.url, params, "ardupilot", 1.5, signing_key=keys["right"],
                            allow_unsigned=True)
    assert c.verdict == PASS, c
    assert "replies are unsigned (signing is off on it; accepted because of " \
           "--signing-allow-unsigned)" in c.detail


def test_signing_autopilot_without_a_key(params, keys):
    with StandInAutopilot() as ap:  # signs, refuses unsigned: our requests go unanswered
        enable_signing(ap.conn, SigningConfig(KEY))
        c = check_autopilot(ap.url, params, "ardupilot", 1.5)
    assert c.verdict == FAIL, c
    first = c.problems[0]  # the reason first, before the unanswered reads it explains
    assert first.startswith("the autopilot signs its messages") and \
        first.endswith("ignores unsigned requests: give --signing-key FILE"), c.problems
    assert c.data["signing"] is False and c.data["signed_heard"] > 0
    with StandInAutopilot() as ap:  # and with the key it passes
        enable_signing(ap.conn, SigningConfig(KEY))
        c = check_autopilot(ap.url, params, "ardupilot", 1.5, signing_key=keys["right"])
    assert c.verdict == PASS, c
    assert "MAVLink2 signed (" in c.detail
