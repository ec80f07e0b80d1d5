"""The service's own command line against SITL: install-service into a temporary prefix,
fill in companion.env for the emulator, expand ExecStart= as systemd does and run it with a
real $NOTIFY_SOCKET. It must say READY=1, pet WATCHDOG=1 tick after tick (on simulator time,
the emulator running 4x real time) and say STOPPING=1 when it stops."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

from companion.cli import main
from companion.zenoh_session import ZenohOptions, open_session
from sim.autopilot.core import DEFAULT_HOME, VehicleConfig
from sim.world import World
from tests.conftest import ROOT
from tests.deploy_support import MAP_HASH, expand_exec, free_port, make_table, read_env_file
from tests.test_deploy_install import read_unit
from tests.test_deploy_watchdog import recv_all


def test_the_unit_command_runs_against_sitl_and_talks_to_systemd(tmp_path, params):
    exe = str(Path(sys.executable).parent / "relay-companion")
    assert main(["install-service", "--prefix", str(tmp_path), "--bin", exe]) == 0
    etc = tmp_path / "etc/convoy-relay"
    make_table(etc / "tables/orbit.table", params)
    ep = f"tcp/127.0.0.1:{free_port()}"
    (etc / "zenoh.json5").write_text(f'{{ mode: "peer", connect: {{ endpoints: ["{ep}"] }} }}')
    cfg = VehicleConfig(udp_port=0, tcp_port=-1, boot_delay_s=0.0, start="air",
                        params={"ROLL_LIMIT_DEG": 55.0})
    d = tempfile.mkdtemp(prefix="sdn")
    sock_path = os.path.join(d, "notify")
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    srv.bind(sock_path)
    try:
        with open_session(ZenohOptions(mode="peer", listen=(ep,))), World([cfg], speedup=4.0) as w:
            w.start()
            env = read_env_file(etc / "companion.env")
            env.update(
                RELAY_PARAMS=str(etc / "params.toml"), RELAY_TABLE=str(etc / "tables/orbit.table"),
                RELAY_ZENOH_CONFIG=str(etc / "zenoh.json5"), RELAY_MAP_HASH=MAP_HASH,
                RELAY_MAVLINK=f"udpout:127.0.0.1:{w.vehicles[0].udp_port}",
                RELAY_RUN_ARGS=(f"--clock telemetry --origin {DEFAULT_HOME[0]},{DEFAULT_HOME[1]} "
                                "--max-ticks 8 --wait-autopilot 30"),
            )
            unit = read_unit((tmp_path / "etc/systemd/system/relay-companion.service").read_text())
            argv = expand_exec(unit["Service"]["ExecStart"], env)
            assert argv[0] == exe and "--uav-id" in argv and "--log" in argv
            child_env = {**os.environ, "NOTIFY_SOCKET": sock_path, "WATCHDOG_USEC": "4000000",
                         "PYTHONUNBUFFERED": "1"}
            res = subprocess.run(argv, env=child_env, capture_output=True, text=True,
                                 timeout=180, cwd=ROOT)
            assert w.error is None, w.error
        assert res.returncode == 0, res.stderr[-3000:]
        msgs = recv_all(srv, 0.3)
    finally:
        srv.close()
        Path(sock_path).unlink(missing_ok=True)
        os.rmdir(d)
    assert msgs and msgs[0].startswith("READY=1"), msgs
    pets = [x for x in msgs if x.startswith("WATCHDOG=1")]
    assert len(pets) == 8, msgs  # one per completed tick
    assert all("STATUS=uav1: " in p for p in pets)
    assert msgs[-1].startswith("STOPPING=1"), msgs
    ticks = [ln for ln in res.stdout.splitlines() if ln.startswith("{")]
    assert len(ticks) == 8  # --log -: one JSON line per tick on stdout (the journal)
