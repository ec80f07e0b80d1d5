"""Launch a REAL ArduPilot ``arduplane`` SITL binary instead of the emulator.

The binary is taken from ``$ARDUPLANE_BIN`` or found as ``arduplane`` on PATH (build it
with ``./waf configure --board sitl && ./waf plane`` in an ArduPilot checkout: it lands in
``build/sitl/bin/arduplane``; see docs/sitl-testing.md). It runs its built-in ``plane``
model by default, or ``--model jsbsim`` (needs JSBSim's ``JSBSim`` binary and ArduPilot's
Rascal aircraft; pass ``model="jsbsim"`` and the extra arguments it needs).

ArduPilot SITL serves MAVLink on TCP 127.0.0.1:(5760 + 10 I) (SERIAL0); this module waits
for that port and gives its address. Every file the binary writes (eeprom.bin, logs) goes
to a private working directory, so parallel instances do not collide.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import socket
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from sim.autopilot.core import DEFAULT_HOME


class RealSitlError(RuntimeError):
    """The binary is missing, did not start, or did not open its port; the message says which."""


def find_arduplane() -> str | None:
    """Path of a usable arduplane binary, or None."""
    env = os.environ.get("ARDUPLANE_BIN")
    if env:
        p = Path(env).expanduser()
        return str(p) if p.is_file() and os.access(p, os.X_OK) else None
    return shutil.which("arduplane")


def skip_reason() -> str | None:
    """One line saying why real-SITL tests cannot run here (None when they can)."""
    env = os.environ.get("ARDUPLANE_BIN")
    if env and find_arduplane() is None:
        return f"ARDUPLANE_BIN={env} is not an executable file"
    if find_arduplane() is None:
        return "no arduplane SITL binary (set ARDUPLANE_BIN or put arduplane on PATH)"
    return None


@dataclass(frozen=True, slots=True)
class RealSitlConfig:
    instance: int = 0
    home: tuple[float, float, float] = DEFAULT_HOME
    home_heading_deg: float = 0.0
    model: str = "plane"
    speedup: float = 1.0
    defaults: str | None = None  # a .parm file, e.g. Tools/autotest/default_params/plane.parm
    extra_args: tuple[str, ...] = field(default_factory=tuple)
    start_timeout_s: float = 30.0

    def tcp_port(self) -> int:
        return 5760 + 10 * self.instance


class RealArduPlane:
    """``with RealArduPlane(cfg) as ap: mavutil.mavlink_connection(ap.url)``."""

    def __init__(self, cfg: RealSitlConfig | None = None, binary: str | None = None) -> None:
        self.cfg = cfg or RealSitlConfig()
        self.binary = binary or find_arduplane()
        if self.binary is None:
            raise RealSitlError(skip_reason() or "no arduplane binary")
        if not (0 <= self.cfg.instance <= 50):
            raise RealSitlError(f"instance {self.cfg.instance!r} must be in 0..50")
        if not (0.1 <= self.cfg.speedup <= 100.0):
            raise RealSitlError(f"speedup {self.cfg.speedup!r} must be in 0.1..100")
        self._dir = tempfile.TemporaryDirectory(prefix="arduplane-")
        self.proc: subprocess.Popen[bytes] | None = None
        self.log_path = Path(self._dir.name) / "arduplane.log"

    @property
    def url(self) -> str:
        return f"tcp:127.0.0.1:{self.cfg.tcp_port()}"

    def command(self) -> list[str]:
        c = self.cfg
        lat, lon, alt = c.home
        args = [str(self.binary), "--model", c.model, "--speedup", f"{c.speedup:g}",
                "--instance", str(c.instance), "--home", f"{lat},{lon},{alt},{c.home_heading_deg}"]
        if c.defaults:
            args += ["--defaults", c.defaults]
        return args + list(c.extra_args)

    def __enter__(self) -> RealArduPlane:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self) -> None:
        if _port_open(self.cfg.tcp_port()):
            raise RealSitlError(f"TCP port {self.cfg.tcp_port()} is already in use (another "
                                "SITL instance?); choose another instance")
        with open(self.log_path, "wb") as log:
            self.proc = subprocess.Popen(self.command(), cwd=self._dir.name, stdout=log,
                                         stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        deadline = time.monotonic() + self.cfg.start_timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                tail = self.log_path.read_text(errors="replace")[-400:]
                raise RealSitlError(f"arduplane exited with {self.proc.returncode}: {tail}")
            if _port_open(self.cfg.tcp_port()):
                return
            time.sleep(0.1)
        self.stop()
        raise RealSitlError(f"arduplane did not open TCP {self.cfg.tcp_port()} within "
                            f"{self.cfg.start_timeout_s:g} s (log: {self.log_path})")

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5.0)
        self.proc = None
        with contextlib.suppress(OSError):
            self._dir.cleanup()


def _port_open(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(0.2)
        return s.connect_ex(("127.0.0.1", port)) == 0
