"""The track publisher: the pure builder, the loop on a ManualClock over real Zenoh, and
`relay-gcs convoy` as a separate OS process (wall time and simulator time)."""

from __future__ import annotations

import itertools
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from companion import messages as m
from companion.clock import ManualClock
from companion.zenoh_session import ZenohOptions, open_session
from gcs_bridge.commands import convoy_cmd
from gcs_bridge.convoy import TrackBuilder, TrackConfig, publish_loop
from gcs_bridge.routes import load_route
from gcs_bridge.sources.base import Fix
from gcs_bridge.sources.route_player import RoutePlayer

ROOT = Path(__file__).resolve().parent.parent
RELAY_GCS = [sys.executable, "-c", "import sys; from gcs_bridge.cli import main; sys.exit(main())"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def write_route(tmp_path: Path) -> Path:
    p = tmp_path / "drive.csv"
    rows = ["t_s,x_m,y_m"] + [f"{t:.1f},{100 + 4 * t:.3f},{200 + 2 * t:.3f}" for t in np.arange(0, 61, 1.0)]
    p.write_text("\n".join(rows) + "\n")
    return p


# --- builder -------------------------------------------------------------------------------
def test_builder_never_publishes_a_flagged_position():
    b = TrackBuilder("nmea:x", TrackConfig(fix_timeout_s=2.0, min_spacing_s=0.2))
    assert b.build(0.0) is None  # nothing before the first good fix
    b.add(Fix(0.0, 0.0, 0.0, False, "GPS fix lost (GGA quality 0)"))
    assert b.build(0.0) is None
    b.add(Fix(1.0, 10.0, 0.0))
    b.add(Fix(1.1, 11.0, 0.0))  # a burst: the newest of it is kept
    b.add(Fix(2.0, 20.0, 0.0))
    msg = b.build(2.0)
    assert msg is not None and msg.fix_ok and [p.x_m for p in msg.recent] == [11.0, 20.0]
    b.add(Fix(3.0, 900.0, 0.0, False, "jump of 880 m in 1.00 s"))
    flagged = b.build(3.0)
    assert flagged is not None and not flagged.fix_ok and "jump of 880 m" in flagged.source
    assert [p.x_m for p in flagged.recent] == [11.0, 20.0]  # the bad point is not there
    b.add(Fix(3.5, 25.0, 0.0))
    assert b.build(3.5).fix_ok  # type: ignore[union-attr]
    stale = b.build(6.0)  # no fix for 2.5 s
    assert stale is not None and not stale.fix_ok and "no good fix for 2.5 s" in stale.source
    assert [msg.seq, flagged.seq, stale.seq] == [1, 2, 4]
    # the track round-trips through the contract's validator
    assert m.decode_track(m.encode_track(stale)) == stale


def test_builder_window_and_planned_path():
    b = TrackBuilder("route:x", TrackConfig(recent_s=3.0, recent_max=100))
    for t in range(10):
        b.add(Fix(float(t), float(t), 0.0))
    plan = [m.TrackPoint(8.5, 0, 0), m.TrackPoint(9.0, 0, 0), m.TrackPoint(10.0, 1, 1)]
    msg = b.build(9.0, plan)
    assert msg is not None
    assert [p.t_s for p in msg.recent] == [6.0, 7.0, 8.0, 9.0]
    assert [p.t_s for p in msg.planned] == [10.0]  # strictly after the last recent point
    m.decode_track(m.encode_track(msg))


@pytest.mark.parametrize("bad", [{"rate_hz": 0}, {"recent_s": -1}, {"horizon_s": -1},
                                 {"horizon_s": 5000, "planned_step_s": 0.5}, {"recent_max": 0}])
def test_bad_track_config(bad):
    with pytest.raises(ValueError):
        TrackConfig(**bad)


# --- the loop on a ManualClock, over real Zenoh ---------------------------------------------
def test_publish_loop_on_manual_clock_over_zenoh(tmp_path):
    route = load_route(write_route(tmp_path))
    ep = f"tcp/127.0.0.1:{free_port()}"
    got: list[m.ConvoyTrackMsg] = []
    alive: list[str] = []
    with open_session(ZenohOptions(mode="peer", listen=(ep,))) as sub_s, open_session(
        ZenohOptions(mode="peer", connect=(ep,))
    ) as pub_s:
        sub_s.declare_subscriber(m.key_track("t1"), lambda s: got.append(m.decode_track(s.payload.to_bytes())))
        sub_s.liveliness().declare_subscriber(
            m.key_alive_gcs("t1"), lambda s: alive.append(str(s.kind)), history=True)
        # wait until the subscriber's declaration has reached the publishing session (real
        # I/O, bounded): a link alone is not enough, the first puts were lost on a loaded box
        probe = pub_s.declare_publisher(m.key_track("t1"))
        for _ in range(250):
            if probe.matching_status.matching:
                break
            time.sleep(0.02)
        probe.undeclare()
        clock = ManualClock(1000.0)
        player = RoutePlayer(route, start_s=1000.0)
        builder = publish_loop(pub_s, player, clock, mission="t1",
                               config=TrackConfig(rate_hz=2.0, horizon_s=5.0), max_messages=20)
        for _ in range(100):
            if len(got) >= 20 and len(alive) >= 2:
                break
            time.sleep(0.02)
    assert builder.seq == 20
    assert [g.seq for g in got] == list(range(1, 21))
    assert [g.stamp_s for g in got] == [1000.0 + 0.5 * i for i in range(20)]  # clock-paced
    last = got[-1]
    assert last.recent[-1].x_m == pytest.approx(100 + 4 * 9.5) and last.fix_ok
    assert len(last.planned) == 10 and last.planned[-1].t_s == pytest.approx(1014.5)
    assert last.planned[-1].y_m == pytest.approx(200 + 2 * 14.5)
    assert alive[0].endswith("PUT") and alive[-1].endswith("DELETE")  # token gone when done


# --- relay-gcs convoy as a separate process ------------------------------------------------
def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT)
    return env


def test_cli_roundtrip_between_processes_wall_time(tmp_path):
    path = write_route(tmp_path)
    route = load_route(path)
    ep = f"tcp/127.0.0.1:{free_port()}"
    got: list[m.ConvoyTrackMsg] = []
    start = float(f"{time.time():.3f}")
    with open_session(ZenohOptions(mode="peer", listen=(ep,))) as s:
        s.declare_subscriber(m.key_track("rt"), lambda smp: got.append(m.decode_track(smp.payload.to_bytes())))
        proc = subprocess.run(
            [*RELAY_GCS, "convoy", "--route", str(path), "--mission", "rt", "--rate", "20",
             "--count", "40", "--start-s", repr(start), "--connect", ep],
            env=_env(), capture_output=True, text=True, timeout=60)
        time.sleep(0.1)
    assert proc.returncode == 0, proc.stderr
    assert "publishing route:drive on convoy-relay/rt/convoy/track at 20 Hz (wall time)" in proc.stdout
    assert "done: 40 messages" in proc.stdout
    assert len(got) >= 10  # the first few may go out before the link is up
    seqs = [g.seq for g in got]
    assert seqs == sorted(seqs) and seqs[-1] == 40
    for g in got:
        p = g.recent[-1]
        want = route.position_at(p.t_s - start)
        assert (p.x_m, p.y_m) == pytest.approx(tuple(want), abs=1e-4)
        assert g.fix_ok and g.source == "route:drive" and g.planned
        assert abs(g.stamp_s - time.time()) < 120.0  # Unix time base


def test_cli_follows_the_simulator_clock(tmp_path):
    path = write_route(tmp_path)
    ep = f"tcp/127.0.0.1:{free_port()}"
    got: list[m.ConvoyTrackMsg] = []
    with open_session(ZenohOptions(mode="peer", listen=(ep,))) as s:
        s.declare_subscriber(m.key_track("simt"), lambda smp: got.append(m.decode_track(smp.payload.to_bytes())))
        proc = subprocess.Popen(
            [*RELAY_GCS, "convoy", "--route", str(path), "--time", "sim", "--mission", "simt",
             "--rate", "2", "--count", "8", "--connect", ep],
            env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            t = 30.0  # simulator time runs much faster than the wall clock here
            deadline = time.monotonic() + 60
            s.put(m.key_sim_clock("simt"), b"{bad json")  # counted and ignored
            while proc.poll() is None and time.monotonic() < deadline:
                s.put(m.key_sim_clock("simt"), m.encode_sim_clock(t))
                t += 0.25
                time.sleep(0.01)
            out, err = proc.communicate(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
    assert proc.returncode == 0, err
    assert got, out
    for g in got:
        assert 30.0 <= g.stamp_s < t
        p = g.recent[-1]
        assert p.x_m == pytest.approx(100 + 4 * p.t_s, abs=1e-6)  # route time = sim time
    stamps = [g.stamp_s for g in got]
    assert all(b - a >= 0.5 - 1e-9 for a, b in itertools.pairwise(stamps))  # 2 Hz of sim time


def test_cli_sim_time_without_a_simulator_fails_clearly(tmp_path, capsys):
    ep = f"tcp/127.0.0.1:{free_port()}"
    rc = convoy_cmd_main(["convoy", "--route", str(write_route(tmp_path)), "--time", "sim",
                          "--sim-wait", "0.2", "--listen", ep])
    assert rc == 1
    assert "no simulator clock on convoy-relay/demo/sim/clock within 0.2 s" in capsys.readouterr().err


def convoy_cmd_main(argv: list[str]) -> int:
    from gcs_bridge.cli import main

    return main(argv)


@pytest.mark.parametrize(
    ("argv", "match"),
    [
        (["--route", "/nonexistent.csv"], "does not exist"),
        (["--case", "no_such_case"], "no built-in route"),
        (["--nmea", "tcp:1.2.3.4:1", "--origin", "51.9,4.4"], "must be udp:HOST:PORT"),
        (["--nmea", "udp:127.0.0.1:1", "--origin", "abc"], "must be LAT,LON"),
        (["--route", "R", "--rate", "0"], "rate_hz must be positive"),
        (["--route", "R", "--mission", "a/b"], "mission"),
        (["--route", "R", "--count", "0"], "--count must be at least 1"),
    ],
)
def test_cli_bad_input_is_a_clear_error(tmp_path, capsys, argv, match):
    argv = [str(write_route(tmp_path)) if a == "R" else a for a in argv]
    assert convoy_cmd_main(["convoy", *argv]) == 2
    assert match in capsys.readouterr().err


def test_cli_bad_route_rows_are_reported(tmp_path, capsys):
    p = tmp_path / "bad.csv"
    p.write_text("t_s,x_m,y_m\n0,0,0\n1,1,0\n0.5,2,0\n")
    assert convoy_cmd_main(["convoy", "--route", str(p)]) == 2
    assert "times must strictly increase, but row 4" in capsys.readouterr().err
    assert convoy_cmd.__doc__ and "relay-gcs convoy" in convoy_cmd.__doc__


def test_cli_nmea_lost_fix_is_flagged_end_to_end(tmp_path):
    """NMEA over UDP into the CLI process; the track says when the fix is lost."""
    from gcs_bridge.sources.nmea import make_sentence

    nmea_port = free_port()
    ep = f"tcp/127.0.0.1:{free_port()}"
    got: list[m.ConvoyTrackMsg] = []
    stop = threading.Event()
    from companion.frames import GeoOrigin

    lat, lon, _ = GeoOrigin(51.9037117, 4.4484964).to_geodetic([150.0, 90.0, 0.0])
    la = f"{int(lat):02d}{(float(lat) - int(lat)) * 60:09.6f}"
    lo = f"{int(lon):03d}{(float(lon) - int(lon)) * 60:09.6f}"
    good = make_sentence(f"GPGGA,120000.00,{la},N,{lo},E,1,08,0.9,5.0,M,47.0,M,,")
    lost = make_sentence("GPGGA,120001.00,,,,,0,00,,,M,,M,,")

    def gps() -> None:
        """Good fixes until a good track has come back, then a lost fix (whatever the load)."""
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            while not stop.is_set():
                fix_seen = any(g.fix_ok for g in got)
                tx.sendto((lost if fix_seen else good).encode(), ("127.0.0.1", nmea_port))
                time.sleep(0.02)

    with open_session(ZenohOptions(mode="peer", listen=(ep,))) as s:
        s.declare_subscriber(m.key_track("nm"), lambda smp: got.append(m.decode_track(smp.payload.to_bytes())))
        th = threading.Thread(target=gps, daemon=True)
        th.start()
        try:
            proc = subprocess.run(
                [*RELAY_GCS, "convoy", "--nmea", f"udp:127.0.0.1:{nmea_port}", "--origin",
                 "51.9037117,4.4484964", "--mission", "nm", "--rate", "10", "--duration", "4",
                 "--connect", ep], env=_env(), capture_output=True, text=True, timeout=60)
        finally:
            stop.set()
            th.join()
    assert proc.returncode == 0, proc.stderr
    ok = [g for g in got if g.fix_ok]
    bad = [g for g in got if not g.fix_ok]
    assert ok and bad, proc.stdout
    assert ok[-1].recent[-1].x_m == pytest.approx(150.0, abs=0.5)
    assert "GPS fix lost" in bad[-1].source and "FLAGGED" in proc.stdout
    for g in got:  # only good positions are ever in the track
        assert all(p.x_m == pytest.approx(150.0, abs=0.5) and p.y_m == pytest.approx(90.0, abs=0.5)
                   for p in g.recent)
