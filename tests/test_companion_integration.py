"""The whole thing as separate OS processes over real sockets on 127.0.0.1, faster than real
time: one emulated world with two vehicles (``relay-sim vehicle --count 2``, which also
publishes the sim clock on Zenoh), the convoy publisher (``relay-gcs convoy --time sim``) and
two ``relay-companion run`` processes (telemetry clock). The UAVs engage, reach their orbits
about 180 degrees apart and follow the convoy; the same with the PX4 personality."""

from __future__ import annotations

import json
import math
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil

from tests._companion_peer import free_tcp_port, make_table

pytestmark = pytest.mark.slow
mav = mavutil.mavlink
HOME = (51.9075, 4.4455, 0.0)  # the emulator's default home = the local frame's origin here
# 2.5x leaves the 2-core CI box headroom for four processes: at 4x under load the companions
# ran late and the PX4 orbit error doubled (a property of the box, not of the product)
SPEEDUP = 2.5
TICKS = 320  # 160 s of simulator time (the pair needs ~100 s to settle its phase)
GUIDANCE = os.environ.get("CONVOY_RELAY_IT_GUIDANCE", "nmpc")  # or lvfg, to compare
EXTRA = os.environ.get("CONVOY_RELAY_IT_ARGS", "").split()


def _free_instance() -> int:
    """An instance I whose UDP 14550+10I.. and TCP 5760+10I.. ports (two vehicles) are free."""
    for inst in np.random.default_rng(os.getpid()).permutation(np.arange(100, 190, 2)):
        ok = True
        for k in (0, 1):
            i = int(inst) + k
            for kind, port in ((socket.SOCK_DGRAM, 14550 + 10 * i), (socket.SOCK_STREAM, 5760 + 10 * i)):
                with socket.socket(socket.AF_INET, kind) as s:
                    try:
                        s.bind(("127.0.0.1", port))
                    except OSError:
                        ok = False
        if ok:
            return int(inst)
    pytest.skip("no free pair of MAVLink instance ports on 127.0.0.1")


def _enable_offboard(tcp_port: int, sysid: int, wall_s: float = 60.0) -> None:
    end = time.monotonic() + wall_s
    while True:  # the world process may still be starting
        try:
            g = mavutil.mavlink_connection(f"tcp:127.0.0.1:{tcp_port}", source_system=255,
                                           source_component=190, retries=0)
            break
        except OSError:
            if time.monotonic() > end:
                raise
            time.sleep(0.5)
    try:
        while time.monotonic() < end:
            g.mav.command_long_send(sysid, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1.0, 6.0, 0, 0, 0, 0, 0)
            hb = g.recv_match(type="HEARTBEAT", blocking=True, timeout=1.0)
            if hb is not None and hb.get_srcSystem() == sysid and (hb.custom_mode >> 16) & 0xFF == 6:
                return
        pytest.fail(f"PX4 {sysid} never entered OFFBOARD (is its companion priming?)")
    finally:
        g.close()


def _cli(module: str) -> list[str]:
    return [sys.executable, "-m", module]


def _angle_sep(a: dict, b: dict) -> float | None:
    if "uav" not in a or "uav" not in b or "orbit0" not in a:
        return None
    cx, cy = a["orbit0"][0], a["orbit0"][1]
    ta = math.atan2(a["uav"][1] - cy, a["uav"][0] - cx)
    tb = math.atan2(b["uav"][1] - cy, b["uav"][0] - cx)
    d = abs((ta - tb + math.pi) % (2 * math.pi) - math.pi)
    return math.degrees(abs(math.pi - d))


@pytest.mark.parametrize("personality", ["ardupilot", "px4"])
def test_two_companions_two_vehicles_convoy_publisher(personality, tmp_path: Path):
    table = make_table(tmp_path / "orbit.table", x0=-1000, y0=-600, size_m=3000)
    route = tmp_path / "route.csv"
    # the convoy drives east at 3 m/s from 300 m north of home
    route.write_text("t_s,x_m,y_m\n" + "".join(f"{t},{80 + 3.0 * t},{300.0}\n"
                                              for t in range(0, 401, 5)))
    inst = _free_instance()
    hub = f"tcp/127.0.0.1:{free_tcp_port()}"
    procs: list[subprocess.Popen] = []
    logs = [tmp_path / "uav1.jsonl", tmp_path / "uav2.jsonl"]
    errs = [tmp_path / f"p{i}.err" for i in range(4)]
    try:
        procs.append(subprocess.Popen(
            [*_cli("sim.cli"), "vehicle", "--personality", personality, "--count", "2",
             "--instance", str(inst), "--start", "air", "--boot-delay", "0",
             "--speedup", str(SPEEDUP), "--listen", hub, "--quiet"],
            stdout=subprocess.DEVNULL, stderr=errs[0].open("w")))
        time.sleep(1.0)
        procs.append(subprocess.Popen(
            [*_cli("gcs_bridge.cli"), "convoy", "--route", str(route), "--time", "sim",
             "--connect", hub, "--quiet"],
            stdout=subprocess.DEVNULL, stderr=errs[1].open("w")))
        for k in (0, 1):
            me, pair = f"uav{k + 1}", f"uav{2 - k}"
            procs.append(subprocess.Popen(
                [*_cli("companion.cli"), "run", "--table", str(table),
                 "--mavlink", f"udpout:127.0.0.1:{14550 + 10 * (inst + k)}",
                 "--uav-id", me, "--pair-id", pair, "--connect", hub,
                 "--listen", f"tcp/127.0.0.1:{free_tcp_port()}", "--clock", "telemetry",
                 "--origin", ",".join(map(str, HOME)), "--log", str(logs[k]),
                 "--max-ticks", str(TICKS), "--wait-autopilot", "60", "--guidance", GUIDANCE, *EXTRA],
                stdout=subprocess.DEVNULL, stderr=errs[2 + k].open("w")))
        if personality == "px4":  # the operator enables OFFBOARD on both, from a GCS
            for k in (0, 1):  # (retried until PX4 reports it: the companion must be priming)
                _enable_offboard(5760 + 10 * (inst + k), inst + k + 1)
        for p in procs[2:]:
            p.wait(timeout=TICKS / 2 / SPEEDUP * 3 + 60)
        assert [p.returncode for p in procs[2:]] == [0, 0], [e.read_text()[-2000:] for e in errs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.terminate()
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
    runs = [[json.loads(x) for x in f.read_text().splitlines()] for f in logs]
    summaries = [json.loads(e.read_text().strip().splitlines()[-1]) for e in errs[2:]]
    for r, s in zip(runs, summaries):
        states = {x["state"] for x in r}
        assert "engaged" in states, s
        assert s["counters"]["commands"] > TICKS / 2
    # the last 40 s of sim time: on their orbits, and about 180 degrees apart
    t_end = min(r[-1]["t"] for r in runs)
    tail = [[x for x in r if x["t"] > t_end - 40 and "uav" in x and "orbit0" in x] for r in runs]
    orbit_err = [np.mean([abs(math.hypot(x["uav"][0] - x["orbit0"][0], x["uav"][1] - x["orbit0"][1])
                              - 45.0) for x in t]) for t in tail]
    height_err = [np.mean([abs(x["uav"][2] - x["orbit0"][2]) for x in t]) for t in tail]
    by_t = {round(x["t"], 1): x for x in tail[1]}
    seps = [s for x in tail[0] if (y := by_t.get(round(x["t"], 1))) is not None
            and (s := _angle_sep(x, y)) is not None]
    if len(seps) < 10:  # ticks of the two processes need not align to 0.1 s: nearest
        t1 = np.array([x["t"] for x in tail[1]])
        seps = [s for x in tail[0] if (s := _angle_sep(x, tail[1][int(np.abs(t1 - x["t"]).argmin())])) is not None]
    print(f"{personality}: orbit error {orbit_err} m, height error {height_err} m, "
          f"separation error {np.mean(seps):.1f} deg (n={len(seps)})")
    assert max(orbit_err) < 12.0
    assert max(height_err) < 4.0
    assert np.mean(seps) < 45.0
    # and they follow the convoy: their orbit centre moved east with it (3 m/s)
    for r in runs:
        first = next(x for x in r if x["state"] == "engaged" and "orbit0" in x)
        assert r[-1]["orbit0"][0] - first["orbit0"][0] > 2.0 * (r[-1]["t"] - first["t"])
