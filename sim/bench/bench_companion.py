"""The companion cycle's own cost and the process's peak memory, measured on a real run.

Processes (all on 127.0.0.1): one emulated ArduPlane world (``relay-sim vehicle``, sim clock
on Zenoh), the convoy publisher (``relay-gcs convoy --time sim``) and one ``relay-companion
run`` (NMPC, telemetry clock, pair configured but absent). Its per-tick JSON log carries
``cost_ms``: telemetry-decoded state in to command out (supervisor, convoy prediction, orbit
lookup, NMPC solve, adapter through the envelope, MAVLink send, Zenoh plan/status
publication), excluding waiting. Peak memory is the companion process's max RSS
(``os.wait4``). Also measured in-process: the cost of decoding one telemetry message.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

HOME = (51.9075, 4.4455, 0.0)


def _free_tcp() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _free_udp() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _table(path: Path) -> Path:
    from companion.orbit_table import GridSpec, write_table

    n = 151
    grid = GridSpec(-1000.0, -600.0, 20.0, n, n)
    off = np.broadcast_to(np.array([0.0, 30.0]), (n, n, 2)).copy()
    return write_table(path, grid=grid, centre_offset_m=off, height_m=np.full((n, n), 80.0),
                       height_std_m=np.zeros((n, n)), valid=np.ones((n, n), bool),
                       map_hash="bench", params_hash="bench", height_inflate_std=0.0,
                       meta={"origin": {"lat_deg": HOME[0], "lon_deg": HOME[1], "alt_m": 0.0}})


def _decode_cost(n: int) -> float:
    """Seconds per telemetry message parsed (bytes -> MAVLink) and validated/decoded into the
    vehicle state (GLOBAL_POSITION_INT, the heaviest: geodetic -> ENU)."""
    from pymavlink import mavutil

    from companion.frames import GeoOrigin
    from companion.mavlink_telemetry import TelemetryDecoder

    tx = mavutil.mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    rx = mavutil.mavlink.MAVLink(None)
    rx.robust_parsing = True
    dec = TelemetryDecoder(origin=GeoOrigin(*HOME), target_system=1, now=time.monotonic)
    bufs = [tx.global_position_int_encode(1000 + k, 519075000 + k, 44455000, 100000, 100000,
                                          0, 2000, 0, 9000).pack(tx) for k in range(n)]
    t0 = time.perf_counter()
    for b in bufs:
        for m in rx.parse_buffer(b) or ():
            dec.handle(m)
    dt = (time.perf_counter() - t0) / n
    if dec.counters:
        raise RuntimeError(f"decode benchmark dropped messages: {dec.counters}")
    return dt


def run(quick: bool) -> dict[str, Any]:
    sim_s = 60.0 if quick else 240.0
    speedup = 4.0
    ticks = int(sim_s / 0.5)
    tmp = Path(tempfile.mkdtemp(prefix="bench-companion-"))
    table = _table(tmp / "orbit.table")
    route = tmp / "route.csv"
    route.write_text("t_s,x_m,y_m\n" + "".join(f"{t},{80 + 3.0 * t},300.0\n"
                                              for t in range(0, int(sim_s) + 200, 5)))
    udp = _free_udp()
    hub = f"tcp/127.0.0.1:{_free_tcp()}"
    log = tmp / "ticks.jsonl"
    py = sys.executable
    procs: list[subprocess.Popen[bytes]] = []
    rusage: Any = None
    try:
        procs.append(subprocess.Popen(
            [py, "-m", "sim.cli", "vehicle", "--udp-port", str(udp), "--tcp-port", "-1",
             "--start", "air", "--boot-delay", "0", "--speedup", str(speedup), "--listen", hub,
             "--quiet"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        time.sleep(1.0)
        procs.append(subprocess.Popen(
            [py, "-m", "gcs_bridge.cli", "convoy", "--route", str(route), "--time", "sim",
             "--connect", hub, "--quiet"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        comp = subprocess.Popen(
            [py, "-m", "companion.cli", "run", "--table", str(table), "--mavlink",
             f"udpout:127.0.0.1:{udp}", "--uav-id", "uav1", "--connect", hub,
             "--clock", "telemetry", "--log", str(log), "--max-ticks", str(ticks),
             "--wait-autopilot", "60"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        procs.append(comp)
        deadline = time.monotonic() + sim_s / speedup * 3 + 60
        while time.monotonic() < deadline:
            pid, status, ru = os.wait4(comp.pid, os.WNOHANG)
            if pid:
                rusage = ru
                comp.returncode = os.waitstatus_to_exitcode(status)
                break
            time.sleep(0.2)
    finally:
        for p in procs:
            if p.returncode is None and p.poll() is None:
                p.terminate()
        for p in procs:
            try:
                p.wait(timeout=10)
            except (subprocess.TimeoutExpired, ChildProcessError):
                p.kill()
    lines = [json.loads(x) for x in log.read_text().splitlines()] if log.exists() else []
    cost = np.array([x["cost_ms"] for x in lines if "cost_ms" in x and "cmd" in x])
    if cost.size == 0:
        raise RuntimeError("the companion produced no commanded ticks; see its stderr")
    solve = np.array([x["solve_ms"] for x in lines if "solve_ms" in x])
    peak_mb = rusage.ru_maxrss / 1024.0 if rusage is not None else float("nan")
    dec_us = _decode_cost(2000) * 1e6
    table_rows = [
        ["cycle cost median (state in -> command out)", round(float(np.median(cost)), 2), "ms"],
        ["cycle cost p99", round(float(np.percentile(cost, 99)), 2), "ms"],
        ["cycle cost max", round(float(cost.max()), 2), "ms"],
        ["guidance solve median", round(float(np.median(solve)), 2), "ms"],
        ["guidance solve p99", round(float(np.percentile(solve, 99)), 2), "ms"],
        ["telemetry decode per message", round(dec_us, 1), "us"],
        ["companion peak RSS", round(peak_mb, 1), "MB"],
        ["commanded ticks measured", int(cost.size), "ticks"],
        ["overruns", int(sum(1 for x in lines if x.get("elapsed_s", 0) > 0.5)), "ticks"],
    ]
    return {"table": table_rows, "cost_ms": cost.tolist(), "peak_rss_mb": peak_mb,
            "sim_s": sim_s, "speedup": speedup}
