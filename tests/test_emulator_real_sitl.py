"""The real-ArduPlane hook: the launcher mechanics (with a stand-in binary), and the same
refusals as the emulator against a REAL arduplane when one is available."""

from __future__ import annotations

import socket
import stat
import sys
from pathlib import Path

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav

from sim.real_sitl import (
    RealArduPlane,
    RealSitlConfig,
    RealSitlError,
    find_arduplane,
    skip_reason,
)

STANDIN = """#!{python}
import socket, sys, time
args = sys.argv[1:]
inst = int(args[args.index("--instance") + 1])
open("args.txt", "w").write(" ".join(args))
s = socket.socket(); s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
s.bind(("127.0.0.1", 5760 + 10 * inst)); s.listen(1)
time.sleep(60)
"""


def _free_instance() -> int:
    for i in range(30, 50):
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", 5760 + 10 * i))
            except OSError:
                continue
            return i
    pytest.skip("no free SITL instance port in 6060..6250")


def test_launcher_with_a_stand_in_binary(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    exe = tmp_path / "arduplane"
    exe.write_text(STANDIN.format(python=sys.executable))
    exe.chmod(exe.stat().st_mode | stat.S_IXUSR)
    monkeypatch.setenv("ARDUPLANE_BIN", str(exe))
    assert find_arduplane() == str(exe)
    assert skip_reason() is None
    inst = _free_instance()
    cfg = RealSitlConfig(instance=inst, speedup=5.0, start_timeout_s=20.0)
    with RealArduPlane(cfg) as ap:
        assert ap.url == f"tcp:127.0.0.1:{5760 + 10 * inst}"
        assert "--model plane --speedup 5 --instance" in " ".join(ap.command())
        assert ap.proc is not None and ap.proc.poll() is None
        proc = ap.proc
    assert proc.poll() is not None  # stopped on exit


def test_missing_or_bad_binary_is_a_clear_error(tmp_path: Path,
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ARDUPLANE_BIN", str(tmp_path / "nope"))
    assert find_arduplane() is None
    assert "not an executable" in (skip_reason() or "")
    with pytest.raises(RealSitlError, match="not an executable"):
        RealArduPlane()
    crash = tmp_path / "crash"
    crash.write_text(f"#!{sys.executable}\nimport sys; print('boom'); sys.exit(3)\n")
    crash.chmod(0o755)
    monkeypatch.setenv("ARDUPLANE_BIN", str(crash))
    with pytest.raises(RealSitlError, match="exited with 3"):
        RealArduPlane(RealSitlConfig(instance=_free_instance())).start()


@pytest.mark.sitl_real
def test_real_arduplane_refuses_like_the_emulator() -> None:
    reason = skip_reason()
    if reason:
        pytest.skip(reason)
    with RealArduPlane(RealSitlConfig(instance=_free_instance(), speedup=5.0)) as ap:
        c = mavutil.mavlink_connection(ap.url, source_system=255, source_component=191)
        hb = c.wait_heartbeat(timeout=60)
        assert hb.autopilot == mav.MAV_AUTOPILOT_ARDUPILOTMEGA and hb.type == mav.MAV_TYPE_FIXED_WING
        sysid = hb.get_srcSystem()

        def ack(command: int) -> int | None:
            m = c.recv_match(type="COMMAND_ACK", blocking=True, timeout=10)
            while m is not None and m.command != command:
                m = c.recv_match(type="COMMAND_ACK", blocking=True, timeout=10)
            return None if m is None else int(m.result)

        c.mav.command_long_send(sysid, 1, mav.MAV_CMD_GUIDED_CHANGE_SPEED, 0, 0, 20, 0, 0, 0, 0, 0)
        assert ack(mav.MAV_CMD_GUIDED_CHANGE_SPEED) == mav.MAV_RESULT_FAILED  # not GUIDED
        c.mav.command_long_send(sysid, 1, mav.MAV_CMD_DO_REPOSITION, 0, -1, 1, 80, 0, 51.9, 4.4,
                                100)
        assert ack(mav.MAV_CMD_DO_REPOSITION) == mav.MAV_RESULT_UNSUPPORTED  # COMMAND_LONG
        c.mav.param_request_read_send(sysid, 1, b"GUIDED_TIMEOUT", -1)
        pv = c.recv_match(type="PARAM_VALUE", blocking=True, timeout=10)
        assert pv is not None and pv.param_value == pytest.approx(3.0)
        c.close()
