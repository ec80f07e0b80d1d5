"""``relay-companion run``: every input is validated before the link is touched (each
rejection path fed), and a short real run against a scripted autopilot over UDP."""

from __future__ import annotations

import json
import subprocess
import sys
import threading

import pytest

from companion.cli import main
from companion.no_fly import MAX_ZONES
from tests._companion_peer import ORIGIN, ScriptedAutopilot, free_udp_port, make_table


@pytest.fixture(scope="module")
def table(tmp_path_factory):
    return make_table(tmp_path_factory.mktemp("t") / "orbit.table")


def base(table, **over):
    args = {"--table": str(table), "--mavlink": "udpout:127.0.0.1:9", "--uav-id": "uav1",
            "--pair-id": "uav2", "--wait-autopilot": "0.2"}
    args.update(over)
    out = ["run"]
    for k, v in args.items():
        if v is True:  # a flag
            out.append(k)
        elif v is not None:
            out += [k, v]
    return out


@pytest.mark.parametrize(
    ("over", "msg"),
    [
        ({"--mavlink": "http://x:1"}, "unknown scheme"),
        ({"--mavlink": "udpout:127.0.0.1:0"}, "not in 1..65535"),
        ({"--uav-id": "uav/1"}, "--uav-id"),
        ({"--pair-id": "uav1"}, "own id"),
        ({"--params": "/nonexistent.toml"}, "cannot read"),
        ({"--table": "/nonexistent.table"}, "nonexistent.table"),
        ({"--connect": "127.0.0.1:7447"}, "not of the form"),
        ({"--zenoh-config": "/nonexistent.json5"}, "does not exist"),
        ({"--origin": "91,4"}, "latitude"),
        ({"--origin": "a,b"}, "LAT,LON"),
        ({"--orbits": "exact"}, "not available on the board"),
        ({"--log": "/nonexistent/dir/x.jsonl"}, "folder does not exist"),
        ({"--target-system": "300"}, "not in 1..255"),
        ({"--px4-stream-hz": "1"}, "px4-stream-hz"),
    ],
)
def test_bad_inputs_are_refused_before_the_link(table, over, msg, capsys):
    assert main(base(table, **over)) == 2
    assert msg in capsys.readouterr().err


def test_damaged_table_is_refused(tmp_path, capsys):
    t = make_table(tmp_path / "o.table")
    raw = bytearray(t.read_bytes())
    raw[-10] ^= 0xFF
    t.write_bytes(bytes(raw))
    assert main(base(t)) == 2
    assert "o.table" in capsys.readouterr().err


def test_table_without_origin_needs_one(tmp_path, capsys):
    import numpy as np

    from companion.orbit_table import GridSpec, write_table

    t = write_table(tmp_path / "n.table", grid=GridSpec(0, 0, 10, 3, 3),
                    centre_offset_m=np.zeros((3, 3, 2)), height_m=np.full((3, 3), 80.0),
                    height_std_m=np.zeros((3, 3)), valid=np.ones((3, 3), bool), map_hash="m",
                    params_hash="p", height_inflate_std=0.0)
    assert main(base(t)) == 2
    assert "--origin" in capsys.readouterr().err


def test_no_autopilot_exits_3(table, capsys):
    port = free_udp_port()
    assert main(base(table, **{"--mavlink": f"udpin:127.0.0.1:{port}"})) == 3
    assert "no autopilot" in capsys.readouterr().err


def run_against_scripted(table, over: dict[str, str],
                         connect_s: float = 10.0) -> tuple[int, str, ScriptedAutopilot]:
    """``relay-companion run`` as a real process against a scripted autopilot over UDP (its
    telemetry fed until the run ends) -> (exit code, stderr, the autopilot, for what it heard)."""
    port = free_udp_port()
    with ScriptedAutopilot(port) as peer:
        stop = threading.Event()

        def feed():
            while not stop.is_set():
                peer.send_telemetry()
                peer.poll(0.05)

        proc = subprocess.Popen(
            [sys.executable, "-m", "companion.cli", *base(table, **{
                "--mavlink": f"udpout:127.0.0.1:{port}",
                "--origin": f"{ORIGIN.lat_deg},{ORIGIN.lon_deg},0", **over})],
            stderr=subprocess.PIPE, text=True)
        th = threading.Thread(target=feed, daemon=True)
        try:
            peer.wait_connected(connect_s)
            th.start()
            rc = proc.wait(timeout=60 + connect_s)
        finally:
            stop.set()
            if th.is_alive():
                th.join(timeout=5)
            if proc.poll() is None:
                proc.kill()
        err = proc.stderr.read()
    return rc, err, peer


def test_runs_against_a_scripted_autopilot_and_reports(table, tmp_path):
    """A real process: heartbeat from comp 191, waits (no track: nothing commanded), STATUSTEXT
    of its state, per-tick JSON lines, a tlog, and a clean stop after --max-ticks."""
    log = tmp_path / "ticks.jsonl"
    tlog = tmp_path / "c.tlog"
    rc, err, peer = run_against_scripted(table, {
        "--max-ticks": "4", "--wait-autopilot": "20", "--log": str(log), "--tlog": str(tlog),
        "--guidance": "lvfg"})
    assert rc == 0, err
    summary = json.loads(err.strip().splitlines()[-1])
    assert summary["state"] == "waiting" and summary["counters"]["ticks"] == 4
    lines = [json.loads(x) for x in log.read_text().splitlines()]
    assert len(lines) == 4 and all(x["state"] == "waiting" for x in lines)
    texts = [m.text for m in peer.of_type("STATUSTEXT")]
    assert any("waiting" in t for t in texts) and any("stopped" in t for t in texts)
    assert not peer.of_type("SET_ATTITUDE_TARGET")  # nothing commanded without a track
    assert tlog.stat().st_size > 0


def test_busy_mavlink_port_is_a_clear_error(table, capsys):
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        assert main(base(table, **{"--mavlink": f"udpin:127.0.0.1:{port}"})) == 4
    assert "cannot open MAVLink" in capsys.readouterr().err


def test_bad_no_fly_files_are_refused_before_the_link(table, tmp_path, capsys, monkeypatch):
    assert main(base(table, **{"--no-fly": str(tmp_path / "none.toml")})) == 2
    assert "none.toml: cannot read the no-fly zone file" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text("[[zone]]\nx_m = 1\ny_m = 2\nradius_m = -5\n")
    assert main(base(table, **{"--no-fly": str(bad)})) == 2
    assert "radius_m must be in (0, 5000]" in capsys.readouterr().err
    good = tmp_path / "good.toml"
    good.write_text("[[zone]]\nx_m = 1\ny_m = 2\nradius_m = 5\n")
    assert main(base(table, **{"--no-fly": str(good), "--guidance": "lvfg"})) == 2
    assert "--guidance lvfg only turns away from no-fly zones" in capsys.readouterr().err
    # the service's variable is the default (and the same refusal)
    monkeypatch.setenv("RELAY_NO_FLY", str(bad))
    assert main(base(table)) == 2
    assert "radius_m must be in" in capsys.readouterr().err


def test_gcs_no_fly_needs_the_nmpc_and_a_clear_setting(table, capsys, monkeypatch):
    assert main(base(table, **{"--gcs-no-fly": True, "--guidance": "lvfg"})) == 2
    assert "--gcs-no-fly needs --guidance nmpc" in capsys.readouterr().err
    monkeypatch.setenv("RELAY_GCS_NO_FLY", "perhaps")
    assert main(base(table)) == 2
    assert "$RELAY_GCS_NO_FLY='perhaps' is not 1/yes/true/on" in capsys.readouterr().err
    monkeypatch.setenv("RELAY_GCS_NO_FLY", "yes")  # the service's variable turns it on
    assert main(base(table, **{"--guidance": "lvfg"})) == 2
    assert "--gcs-no-fly needs --guidance nmpc" in capsys.readouterr().err


def test_runs_with_no_fly_zones_built_into_the_nmpc(table, tmp_path):
    """A real process with --no-fly: the NMPC is built with the zone slots and says the zones."""
    zones = tmp_path / "z.toml"
    zones.write_text('[[zone]]\nname = "depot"\nx_m = 500\ny_m = 500\nradius_m = 40\n'
                     '[[zone]]\nx_m = -500\ny_m = 500\nradius_m = 40\n')
    rc, err, _ = run_against_scripted(table, {"--max-ticks": "2", "--wait-autopilot": "60",
                                              "--no-fly": str(zones)}, connect_s=60.0)
    assert rc == 0, err
    assert "(2 NMPC zone slots): depot: (500, 500) m, r 40 m; zone 2:" in err


def test_runs_with_gcs_no_fly_built_for_every_zone_a_set_may_bring(table, tmp_path):
    """--gcs-no-fly: the NMPC gets MAX_ZONES slots whatever the file has."""
    rc, err, _ = run_against_scripted(table, {"--max-ticks": "2", "--wait-autopilot": "60",
                                              "--gcs-no-fly": True}, connect_s=60.0)
    assert rc == 0, err
    assert f"no-fly zones from no file ({MAX_ZONES} NMPC zone slots): none; and the GCS's sets" in err
