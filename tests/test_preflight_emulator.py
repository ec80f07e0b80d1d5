"""`relay-companion preflight` against the SITL autopilot emulator (sim.world: the ArduPlane
and PX4 personalities on a real JSBSim aircraft, a real MAVLink endpoint on 127.0.0.1):
all green on a good setup; each check red, with its reason, when its condition is broken
(bad table, wrong map hash, wrong autopilot kind, GUIDED_TIMEOUT out of range, no Zenoh peer)."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import pytest

from sim.autopilot.core import VehicleConfig
from sim.world import World
from tests.deploy_support import free_port
from tests.test_preflight_cmd import ALL_PASS, preflight

# The emulator's ArduPlane defaults are real ArduPlane's (ROLL_LIMIT_DEG 45); the default
# envelope banks to 50 deg, so a fit setup raises the autopilot's roll limit to match.
FIT = {"ROLL_LIMIT_DEG": 55.0}


@contextmanager
def emulator(personality: str = "ardupilot", **params: float) -> Iterator[str]:
    cfg = VehicleConfig(personality=personality, udp_port=0, tcp_port=-1, boot_delay_s=0.0,
                        params=dict(params))
    with World([cfg], speedup=1.0) as w:
        w.start()
        yield f"udpout:127.0.0.1:{w.vehicles[0].udp_port}"
        assert w.error is None, w.error


@pytest.fixture(scope="module")
def arduplane() -> Iterator[str]:
    with emulator("ardupilot", **FIT) as url:
        yield url


def test_all_green_against_the_emulator(capsys, arduplane, good_table, zenoh_peer):
    rc, v, out = preflight(capsys, table=good_table, mavlink=arduplane, connect=zenoh_peer)
    assert rc == 0 and v == ALL_PASS, out
    assert "ArduPilot fixed-wing system 1, firmware 4.6.0" in out
    assert "GUIDED_TIMEOUT 3 s, AIRSPEED_MIN 10 m/s, AIRSPEED_MAX 30 m/s, ROLL_LIMIT_DEG 55 deg" in out


def test_bad_table_red(capsys, arduplane, tmp_path, good_table, zenoh_peer):
    cut = tmp_path / "cut.table"
    cut.write_bytes(good_table.read_bytes()[:-1000])  # a half-copied file
    rc, v, out = preflight(capsys, table=cut, mavlink=arduplane, connect=zenoh_peer)
    assert rc == 1 and v == {**ALL_PASS, "table": "FAIL"}, out
    assert "truncated" in out


def test_wrong_map_hash_red(capsys, arduplane, good_table, zenoh_peer):
    rc, v, out = preflight(capsys, table=good_table, mavlink=arduplane, connect=zenoh_peer,
                           map_hash="e" * 64)
    assert rc == 1 and v == {**ALL_PASS, "table": "FAIL"}, out
    assert "built for another map (map hash aaaaaaaaaaaaaaaa..., expected eeeeeeeeeeeeeeee...)" in out


def test_no_zenoh_peer_red(capsys, arduplane, good_table):
    dead = f"tcp/127.0.0.1:{free_port()}"
    rc, v, out = preflight(capsys, table=good_table, mavlink=arduplane, connect=dead)
    assert rc == 1 and v == {**ALL_PASS, "zenoh": "FAIL"}, out
    assert "no Zenoh router or peer reachable" in out


def test_wrong_autopilot_kind_red(capsys, good_table, zenoh_peer):
    with emulator("px4") as url:
        rc, v, out = preflight(capsys, table=good_table, mavlink=url, connect=zenoh_peer)
        assert rc == 1 and v == {**ALL_PASS, "autopilot": "FAIL"}, out
        assert "expected ArduPilot, but system 1 is PX4" in out
        rc, v, out = preflight(capsys, table=good_table, mavlink=url, connect=zenoh_peer,
                               extra=("--autopilot", "px4"))
        # stock PX4's COM_OBL_RC_ACT (Position mode) warns: test_preflight_px4.py
        assert rc == 0 and v == {**ALL_PASS, "autopilot": "WARN"}, out
        assert "PX4 fixed-wing system 1, firmware 1.15.0" in out and "COM_OF_LOSS_T 1 s" in out


def test_guided_timeout_out_of_range_red(capsys, good_table, zenoh_peer):
    with emulator("ardupilot", GUIDED_TIMEOUT=20.0, **FIT) as url:
        rc, v, out = preflight(capsys, table=good_table, mavlink=url, connect=zenoh_peer)
    assert rc == 1 and v == {**ALL_PASS, "autopilot": "FAIL"}, out
    assert "GUIDED_TIMEOUT = 20 s must be in [1, 5]" in out


def test_default_roll_limit_below_the_envelope_red(capsys, good_table, zenoh_peer):
    with emulator("ardupilot") as url:
        rc, v, out = preflight(capsys, table=good_table, mavlink=url, connect=zenoh_peer)
    assert rc == 1 and v["autopilot"] == "FAIL"
    assert "ROLL_LIMIT_DEG = 45 deg must be in [50, 75]" in out
