"""`relay-companion preflight` end to end: real table files, the real NMPC, a real Zenoh peer
and a small stand-in MAVLink autopilot (real pymavlink over UDP on 127.0.0.1) whose answers
each test sets: every rejection path of every check. The same checks against the SITL
emulator (good setup, bad table, wrong map hash, wrong kind, GUIDED_TIMEOUT, no Zenoh peer)
are in test_preflight_emulator.py."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from companion.cli import main
from tests.conftest import ROOT
from tests.deploy_support import MAP_HASH, StandInAutopilot, free_port, make_table

DEFAULT_PARAMS = ROOT / "params" / "default.toml"


def preflight(capsys, *, table: Path, mavlink: str, connect: str | None, extra: tuple[str, ...] = (),
              params: Path = DEFAULT_PARAMS, map_hash: str | None = MAP_HASH) -> tuple[int, dict[str, str], str]:
    argv = ["preflight", "--params", str(params), "--table", str(table), "--mavlink", mavlink,
            "--solver-ticks", "3", "--mavlink-timeout-s", "1.5", "--zenoh-timeout-s", "1", *extra]
    if map_hash is not None:
        argv += ["--map-hash", map_hash]
    if connect is not None:
        argv += ["--connect", connect]
    rc = main(argv)
    out = capsys.readouterr().out
    verdicts = {}
    for line in out.splitlines():
        if line.startswith("["):
            verdict, name = line[1:5], line[7:].split()[0]
            verdicts[name] = verdict
    return rc, verdicts, out


ALL_PASS = dict.fromkeys(("params", "table", "no-fly", "solver", "autopilot", "zenoh"), "PASS")


def test_all_green_on_a_good_setup(capsys, good_table, zenoh_peer):
    with StandInAutopilot() as ap:
        rc, v, out = preflight(capsys, table=good_table, mavlink=ap.url, connect=zenoh_peer)
    assert v == ALL_PASS, out
    assert rc == 0 and "FIT TO FLY: all 6 checks passed" in out
    assert list(v) == ["params", "table", "no-fly", "solver", "autopilot", "zenoh"]  # in this order
    assert "margin" in out and "ms budget" in out  # the solver reports its measured margin
    assert "GUIDED_TIMEOUT 3 s" in out and "firmware 4.6.0" in out
    assert {"GUIDED_TIMEOUT", "AIRSPEED_MIN", "AIRSPEED_MAX", "ROLL_LIMIT_DEG"} <= set(ap.requests)


def test_table_for_other_params_is_red(capsys, tmp_path, params, zenoh_peer):
    other = make_table(tmp_path / "o.table", params, params_hash="d" * 64)
    with StandInAutopilot() as ap:
        rc, v, out = preflight(capsys, table=other, mavlink=ap.url, connect=zenoh_peer)
    assert rc == 1 and v["table"] == "FAIL" and "built with other parameters" in out


def test_unchecked_map_hash_is_not_fit(capsys, good_table, zenoh_peer, monkeypatch):
    monkeypatch.delenv("RELAY_MAP_HASH", raising=False)
    with StandInAutopilot() as ap:
        rc, v, out = preflight(capsys, table=good_table, mavlink=ap.url, connect=zenoh_peer,
                               map_hash=None)
    assert rc == 1 and v["table"] == "FAIL" and "map hash NOT checked" in out


@pytest.mark.parametrize(
    ("change", "reason"),
    [
        ({"GUIDED_TIMEOUT": 0.5}, "GUIDED_TIMEOUT = 0.5 s must be in [1, 5]"),
        ({"AIRSPEED_MIN": 15.0}, "AIRSPEED_MIN = 15 m/s must be in [5, 12]"),
        ({"AIRSPEED_MAX": 25.0}, "AIRSPEED_MAX = 25 m/s must be in [30, 80]"),
        ({"ROLL_LIMIT_DEG": 35.0}, "ROLL_LIMIT_DEG = 35 deg must be in [50, 75]"),
        ({"ROLL_LIMIT_DEG": None}, "ROLL_LIMIT_DEG: no PARAM_VALUE answer"),
    ],
)
def test_autopilot_parameter_out_of_range_is_red(capsys, good_table, zenoh_peer, change, reason):
    ap_params = {**StandInAutopilot.ARDUPILOT_PARAMS, **change}
    ap_params = {k: v for k, v in ap_params.items() if v is not None}
    with StandInAutopilot(params=ap_params) as ap:
        rc, v, out = preflight(capsys, table=good_table, mavlink=ap.url, connect=zenoh_peer)
    assert rc == 1 and v == {**ALL_PASS, "autopilot": "FAIL"}, out
    assert reason in out


def test_px4_offboard_loss_timeout_and_old_firmware(capsys, good_table, zenoh_peer):
    from tests.test_preflight_px4 import FIT_PX4

    with StandInAutopilot("px4", params=FIT_PX4, version=(1, 15, 2)) as ap:
        rc, v, out = preflight(capsys, table=good_table, mavlink=ap.url, connect=zenoh_peer,
                               extra=("--autopilot", "px4"))
    assert rc == 0 and v == ALL_PASS and "COM_OF_LOSS_T 1 s" in out, out
    with StandInAutopilot("px4", params={**FIT_PX4, "COM_OF_LOSS_T": 10.0},
                          version=(1, 12, 0)) as ap:
        rc, v, out = preflight(capsys, table=good_table, mavlink=ap.url, connect=zenoh_peer,
                               extra=("--autopilot", "px4"))
    assert rc == 1 and v["autopilot"] == "FAIL"
    assert "[FAIL] COM_OF_LOSS_T = 10 s a dead companion's last setpoint is flown for 10 s" in out
    assert "firmware 1.12.0 is older than the supported 1.14.0" in out


def test_silent_autopilot_and_no_version_answer(capsys, good_table, zenoh_peer):
    with StandInAutopilot(answer_version=False) as ap:
        rc, v, out = preflight(capsys, table=good_table, mavlink=ap.url, connect=zenoh_peer)
    assert rc == 1 and "no AUTOPILOT_VERSION answer" in out
    nobody = StandInAutopilot()  # bound but never started: nothing answers
    try:
        rc, v, out = preflight(capsys, table=good_table, mavlink=nobody.url, connect=zenoh_peer,
                               extra=("--mavlink-timeout-s", "1"))
    finally:
        nobody.conn.close()
    assert rc == 1 and v["autopilot"] == "FAIL" and "no autopilot heartbeat" in out
    rc, v, out = preflight(capsys, table=good_table, mavlink="bogus:1", connect=zenoh_peer)
    assert rc == 1 and v["autopilot"] == "FAIL" and "unknown scheme" in out


def test_no_zenoh_peer_is_red(capsys, good_table, tmp_path):
    dead = f"tcp/127.0.0.1:{free_port()}"  # nobody listens there
    with StandInAutopilot() as ap:
        rc, v, out = preflight(capsys, table=good_table, mavlink=ap.url, connect=dead)
        assert rc == 1 and v == {**ALL_PASS, "zenoh": "FAIL"}, out
        assert f"no Zenoh router or peer reachable at {dead}" in out
        cfg = tmp_path / "z.json5"
        cfg.write_text((ROOT / "companion/deploy/zenoh.json5").read_text())  # the skeleton
        rc, v, out = preflight(capsys, table=good_table, mavlink=ap.url, connect=None,
                               extra=("--zenoh-config", str(cfg)))
        assert rc == 1 and v["zenoh"] == "FAIL" and "no Zenoh endpoint to reach" in out
        cfg.write_text('{ mode: "client", connect: { endpoints: ["' + dead + '"] } }')
        rc, v, out = preflight(capsys, table=good_table, mavlink=ap.url, connect=None,
                               extra=("--zenoh-config", str(cfg)))
        assert rc == 1 and v["zenoh"] == "FAIL" and "cannot reach" in out


def test_solver_over_budget_is_red(capsys, tmp_path, good_table, zenoh_peer):
    text = DEFAULT_PARAMS.read_text().replace("tick_s = 0.5 ", "tick_s = 0.00001 ")
    assert "tick_s = 0.00001" in text
    fast = tmp_path / "fast.toml"
    fast.write_text(text)
    with StandInAutopilot() as ap:
        rc, v, out = preflight(capsys, table=good_table, mavlink=ap.url, connect=zenoh_peer,
                               params=fast)
    assert rc == 1 and v["solver"] == "FAIL" and "exceeds the 0 ms tick budget" in out


def test_invalid_params_fail_and_dependent_checks_skip(capsys, tmp_path, good_table, zenoh_peer):
    bad = tmp_path / "bad.toml"
    bad.write_text(DEFAULT_PARAMS.read_text().replace("r_d_m = 45.0", "r_d_m = -45.0"))
    rc, v, out = preflight(capsys, table=good_table, mavlink="udpout:127.0.0.1:9", connect=zenoh_peer,
                           params=bad)
    assert rc == 1 and v["params"] == "FAIL" and "r_d_m" in out
    assert v["table"] == v["solver"] == v["autopilot"] == "SKIP"


def test_usage_errors_and_json(capsys, good_table, zenoh_peer, monkeypatch):
    for var in ("RELAY_PARAMS", "RELAY_TABLE", "RELAY_MAVLINK"):
        monkeypatch.delenv(var, raising=False)
    assert main(["preflight", "--params", str(DEFAULT_PARAMS)]) == 2
    assert "--table, --mavlink required" in capsys.readouterr().err
    with StandInAutopilot() as ap:
        rc = main(["preflight", "--params", str(DEFAULT_PARAMS), "--table", str(good_table),
                   "--mavlink", ap.url, "--map-hash", MAP_HASH, "--connect", zenoh_peer,
                   "--solver-ticks", "2", "--json"])
    doc = json.loads(capsys.readouterr().out)
    assert rc == 0 and doc["fit_to_fly"] is True
    solver = next(c for c in doc["checks"] if c["name"] == "solver")
    assert solver["data"]["margin_s"] == pytest.approx(solver["data"]["budget_s"] - solver["data"]["worst_tick_s"])


def test_defaults_come_from_the_service_env_file(capsys, good_table, zenoh_peer, monkeypatch):
    with StandInAutopilot() as ap:
        for k, val in {"RELAY_PARAMS": str(DEFAULT_PARAMS), "RELAY_TABLE": str(good_table),
                       "RELAY_MAVLINK": ap.url, "RELAY_MAP_HASH": MAP_HASH,
                       "RELAY_AUTOPILOT": "ardupilot"}.items():
            monkeypatch.setenv(k, val)
        rc = main(["preflight", "--connect", zenoh_peer, "--solver-ticks", "2"])
    assert rc == 0, capsys.readouterr().out


def test_solver_that_raises_or_returns_garbage_is_red_not_a_crash(params, monkeypatch):
    """The service's loop must survive these; preflight reports them with the reason."""
    import dataclasses

    import numpy as np

    from companion import nmpc as nmpc_mod
    from companion.preflight import check_solver

    real_step = nmpc_mod.Nmpc.step

    def raising(self, inp):
        raise RuntimeError("Error in Function::call\n... Evaluation failed")

    monkeypatch.setattr(nmpc_mod.Nmpc, "step", raising)
    c = check_solver(params, None, ticks=3)
    assert c.verdict == "FAIL" and "tick 1 of the sample problem raised" in c.detail
    assert c.problems == ("RuntimeError: ... Evaluation failed",)

    def garbage(self, inp):
        out = real_step(self, inp)
        states = np.array(out.plan.states)
        states[2, 0] = np.nan
        return dataclasses.replace(out, plan=dataclasses.replace(out.plan, states=states))

    monkeypatch.setattr(nmpc_mod.Nmpc, "step", garbage)
    c = check_solver(params, None, ticks=3)
    assert c.verdict == "FAIL" and "non-finite plan" in c.detail

    def unbuildable(self, *a, **k):
        raise RuntimeError("compiling the NMPC failed: no space left on device")

    monkeypatch.setattr(nmpc_mod.Nmpc, "__init__", unbuildable)
    c = check_solver(params, None, ticks=3)
    assert c.verdict == "FAIL" and "could not be built" in c.detail and "no space left" in c.detail


def test_serial_link_through_a_pseudo_terminal(capsys, good_table, zenoh_peer):
    """The board's wiring path: RELAY_MAVLINK=/dev/...,BAUD opened through pyserial (a pty
    stands in for the UART to TELEM2)."""
    with StandInAutopilot(pty=True) as ap:
        assert ap.url.startswith("/dev/pts/") and ap.url.endswith(",57600")
        rc, v, out = preflight(capsys, table=good_table, mavlink=ap.url, connect=zenoh_peer)
    assert rc == 0 and v == ALL_PASS, out
    assert "GUIDED_TIMEOUT 3 s" in out
    rc, v, out = preflight(capsys, table=good_table, mavlink="/dev/ttyNOPE9,57600",
                           connect=zenoh_peer)
    assert rc == 1 and v["autopilot"] == "FAIL" and "cannot open /dev/ttyNOPE9,57600" in out


def test_px4_integer_parameters_are_sent_as_their_bytes():
    """PX4 puts an INT32 parameter's bytes in PARAM_VALUE's float; ArduPilot casts it."""
    import struct

    from pymavlink import mavutil

    from companion.preflight import param_as_float

    m = mavutil.mavlink
    as_float = struct.unpack("<f", struct.pack("<i", 7))[0]
    px4 = m.MAVLink_param_value_message(b"COM_OBL_RC_ACT", as_float, m.MAV_PARAM_TYPE_INT32, 1, 0)
    assert param_as_float(px4, "px4") == 7.0
    ap = m.MAVLink_param_value_message(b"SYSID_THISMAV", 7.0, m.MAV_PARAM_TYPE_INT32, 1, 0)
    assert param_as_float(ap, "ardupilot") == 7.0
    real = m.MAVLink_param_value_message(b"COM_OF_LOSS_T", 1.5, m.MAV_PARAM_TYPE_REAL32, 1, 0)
    assert param_as_float(real, "px4") == 1.5


def test_no_fly_zones_are_checked_and_built_into_the_solver(capsys, tmp_path, good_table, zenoh_peer,
                                                            monkeypatch):
    zones = tmp_path / "z.toml"
    zones.write_text('[[zone]]\nname = "depot"\nx_m = 40\ny_m = 0\nradius_m = 15\n')
    with StandInAutopilot() as ap:
        rc, v, out = preflight(capsys, table=good_table, mavlink=ap.url, connect=zenoh_peer,
                               extra=("--no-fly", str(zones)))
        assert rc == 0 and v == ALL_PASS, out
        assert "1 zone(s) from" in out and "depot: (40, 0) m, r 15 m" in out
        assert "1 zone slot(s)) built in" in out  # the solver is timed as run builds it
        # with --gcs-no-fly, as run builds it then: every slot a GCS set may fill
        rc, v, out = preflight(capsys, table=good_table, mavlink=ap.url, connect=zenoh_peer,
                               extra=("--no-fly", str(zones), "--gcs-no-fly"))
        assert rc == 0 and v == ALL_PASS, out
        assert "8 zone slot(s)) built in" in out
        monkeypatch.setenv("RELAY_GCS_NO_FLY", "maybe")
        assert main(["preflight", "--params", str(DEFAULT_PARAMS), "--table", str(good_table),
                     "--mavlink", ap.url]) == 2
        assert "$RELAY_GCS_NO_FLY='maybe' is not" in capsys.readouterr().err
        monkeypatch.delenv("RELAY_GCS_NO_FLY")
        bad = tmp_path / "bad.toml"
        bad.write_text('[[zone]]\nx_m = 40\nradius_m = 15\n')
        monkeypatch.setenv("RELAY_NO_FLY", str(bad))  # the service's variable is the default
        rc, v, out = preflight(capsys, table=good_table, mavlink=ap.url, connect=zenoh_peer)
    assert rc == 1 and v == {**ALL_PASS, "no-fly": "FAIL"}, out
    assert "needs lat_deg and lon_deg, or x_m and y_m (has x_m)" in out


def test_no_fly_check_places_geodetic_zones_only_with_an_origin(tmp_path):
    from companion.preflight import FAIL, PASS, SKIP, check_no_fly

    zones = tmp_path / "z.toml"
    zones.write_text('[[zone]]\nx_m = 40\ny_m = 0\nradius_m = 15\n')

    class Table:
        path = "t.table"

        def __init__(self, meta):
            self.header = {"meta": meta}

    assert check_no_fly(None, None)[0].verdict == PASS  # none given: nothing to check
    assert check_no_fly(zones, None)[0].verdict == SKIP  # the table failed already
    assert check_no_fly(zones, Table({}))[0].verdict == PASS  # map-frame zones need no origin
    geo = tmp_path / "g.toml"
    geo.write_text('[[zone]]\nlat_deg = 51.91\nlon_deg = 4.45\nradius_m = 15\n')
    c, z = check_no_fly(geo, Table({}))
    assert c.verdict == FAIL and "needs the map's WGS84 origin" in c.detail and z is None
    assert check_no_fly(geo, Table({"origin": {"lat_deg": 51.9, "lon_deg": 4.45}}))[0].ok
    c, z = check_no_fly(zones, Table({"origin": {"lat_deg": 95.0, "lon_deg": 4.0}}))
    assert c.verdict == FAIL and "bad origin in the table header" in c.detail and z is None
