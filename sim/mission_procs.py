"""Child processes of a mission: started in their own process groups with their output in
log files, watched, and always stopped (SIGINT, then SIGTERM, then SIGKILL) on the way out.

Every port is free-picked on 127.0.0.1. Console scripts are the venv's own (the scripts
next to ``sys.executable``), falling back to ``python -m <package>.cli``.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

_CLI_MODULES = {"relay-sim": "sim.cli", "relay-gcs": "gcs_bridge.cli",
                "relay-companion": "companion.cli"}


class MissionError(RuntimeError):
    """The mission cannot go on (a child died, a step timed out); the message says which."""


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def script(name: str) -> list[str]:
    """argv prefix for one of our console scripts, from this interpreter's venv."""
    exe = Path(sys.executable).parent / name
    if exe.is_file() and os.access(exe, os.X_OK):
        return [str(exe)]
    return [sys.executable, "-m", _CLI_MODULES[name]]


@dataclass(slots=True)
class Child:
    name: str
    argv: list[str]
    log_path: Path
    proc: subprocess.Popen[bytes]
    log_file: IO[bytes]
    critical: bool = True  # its death ends the mission
    started_s: float = field(default_factory=time.monotonic)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def tail(self, n: int = 12) -> str:
        try:
            lines = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join("    " + ln for ln in lines[-n:])


class Children:
    """Context manager: every child started through it is stopped on exit, whatever happens."""

    def __init__(self, log_dir: Path, env: dict[str, str] | None = None) -> None:
        self.log_dir = log_dir
        self.children: list[Child] = []
        self.env = dict(os.environ if env is None else env)
        self.env.setdefault("PYTHONUNBUFFERED", "1")
        self._before_stop: list[Callable[[], object]] = []

    def before_stop(self, fn: Callable[[], object]) -> None:
        """Call ``fn`` before the children are stopped (e.g. close a client of one of them)."""
        self._before_stop.append(fn)

    def __enter__(self) -> Children:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop_all()

    def start(self, name: str, argv: Sequence[str], *, critical: bool = True,
              stdin: bool = False, append: bool = False) -> Child:
        log_path = self.log_dir / f"{name}.log"
        # a run again in the same folder: fresh logs, no stale READY (a restart appends)
        log_file = log_path.open("ab" if append else "wb")
        log_file.write(f"$ {' '.join(argv)}\n".encode())
        log_file.flush()
        try:
            proc = subprocess.Popen(
                list(argv), stdout=log_file, stderr=subprocess.STDOUT,
                stdin=subprocess.PIPE if stdin else subprocess.DEVNULL, env=self.env,
                start_new_session=True)  # own process group: Ctrl-C reaches only us
        except OSError as exc:
            log_file.close()
            raise MissionError(f"cannot start {name} ({argv[0]}): {exc}") from exc
        child = Child(name, list(argv), log_path, proc, log_file, critical)
        self.children.append(child)
        self._write_index()
        return child

    def _write_index(self) -> None:
        """``processes.json``: every child's name, pid and command (for people and tests)."""
        doc = [{"name": c.name, "pid": c.proc.pid, "argv": c.argv, "log": c.log_path.name}
               for c in self.children]
        with contextlib.suppress(OSError):
            (self.log_dir / "processes.json").write_text(json.dumps(doc, indent=1) + "\n")

    def kill(self, child: Child) -> int | None:
        """SIGKILL to the child's process group, as a crash looks; it is no longer critical
        (its death does not end the mission). Returns its exit code (-9)."""
        child.critical = False
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(child.proc.pid, signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            child.proc.wait(5.0)
        with contextlib.suppress(OSError):
            child.log_file.close()
        return child.proc.poll()

    def restart(self, child: Child) -> Child:
        """The same command line again, in ``child``'s place (its log file continues)."""
        new = self.start(child.name, child.argv, stdin=child.proc.stdin is not None,
                         append=True)
        self.children.remove(new)
        self.children[self.children.index(child)] = new
        self._write_index()
        return new

    def check(self) -> None:
        """Raise if a critical child has exited."""
        for c in self.children:
            if c.critical and not c.alive():
                raise MissionError(f"{c.name} exited with code {c.proc.returncode}; its log "
                                   f"{c.log_path}:\n{c.tail()}")

    def send(self, child: Child, line: str) -> None:
        if child.proc.stdin is not None and child.alive():
            with contextlib.suppress(OSError, ValueError):
                child.proc.stdin.write((line + "\n").encode())
                child.proc.stdin.flush()

    def stop(self, child: Child, grace_s: float = 4.0) -> int | None:
        """SIGINT, then SIGTERM, then SIGKILL to the child's process group."""
        if child.proc.stdin is not None:
            with contextlib.suppress(OSError, ValueError):
                child.proc.stdin.close()
        for sig, wait_s in ((signal.SIGINT, grace_s), (signal.SIGTERM, 2.0),
                            (signal.SIGKILL, 2.0)):
            if child.proc.poll() is not None:
                break
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(child.proc.pid, sig)
            with contextlib.suppress(subprocess.TimeoutExpired):
                child.proc.wait(wait_s)
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(child.proc.pid, signal.SIGKILL)  # strays left in the group, if any
        with contextlib.suppress(OSError):
            child.log_file.close()
        return child.proc.poll()

    def stop_all(self) -> None:
        for fn in self._before_stop:
            with contextlib.suppress(Exception):
                fn()
        self._before_stop = []
        # reverse start order: consumers first, the world (their clock) last
        for c in reversed(self.children):
            with contextlib.suppress(Exception):
                self.stop(c)


def wait_for(cond: Callable[[], object], timeout_s: float, what: str,
             children: Children | None = None, period_s: float = 0.05) -> object:
    """Poll ``cond`` until truthy; raise MissionError naming ``what`` on timeout."""
    deadline = time.monotonic() + timeout_s
    while True:
        got = cond()
        if got:
            return got
        if children is not None:
            children.check()
        if time.monotonic() > deadline:
            raise MissionError(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(period_s)


def log_match(child: Child, pattern: str) -> re.Match[str] | None:
    """The first line of the child's log matching ``pattern``, if any."""
    try:
        text = child.log_path.read_text(errors="replace")
    except OSError:
        return None
    return re.search(pattern, text, re.MULTILINE)
