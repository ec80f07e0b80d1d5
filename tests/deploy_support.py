"""Helpers for the deploy, preflight, security and mission tests: free loopback ports,
polling, small real orbit tables."""

from __future__ import annotations

import socket
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from companion.orbit_table import GridSpec, table_params_hash, write_table
from companion.params import Params

MAP_HASH = "a" * 64


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_for(pred: Callable[[], bool], timeout_s: float = 3.0) -> bool:
    """Poll ``pred`` every 20 ms until it holds or ``timeout_s`` passes (its last value)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.02)
    return pred()


def route_area_table(out: Path, case: str, duration_s: float, margin_m: float = 30.0) -> Path:
    """A small orbit table covering ``case``'s route for ``duration_s`` + 15 s (the settle),
    built by the real CLI in its own process."""
    import subprocess
    import sys

    from sim.mission import load_case_route

    route = load_case_route(case)
    xy = np.array([route.position_at(t) for t in np.arange(0.0, duration_s + 15.0, 0.5)])
    lo, hi = xy.min(axis=0) - margin_m, xy.max(axis=0) + margin_m
    res = subprocess.run(
        [sys.executable, "-m", "gcs_bridge.cli", "tables", "build", "--out", str(out),
         "--area", f"{lo[0]:.0f},{lo[1]:.0f},{hi[0]:.0f},{hi[1]:.0f}", "--workers", "1",
         "--no-progress"], capture_output=True, text=True, timeout=240)
    assert res.returncode == 0, res.stderr[-2000:]
    return out


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def make_table(path: Path, params: Params, *, map_hash: str = MAP_HASH, n: int = 120,
               height_m: float = 60.0, params_hash: str | None = None) -> Path:
    """A real table (the tables engineer's writer) on an n x n grid of 2 m cells about 0."""
    grid = GridSpec(origin_x_m=-n, origin_y_m=-n, step_m=2.0, nx=n, ny=n)
    off = np.zeros((n, n, 2))
    off[..., 0] = 10.0
    h = np.full((n, n), height_m)
    std = np.full((n, n), 0.5)
    valid = np.ones((n, n), dtype=bool)
    valid[:5, :5] = False
    return write_table(path, grid=grid, centre_offset_m=off, height_m=h, height_std_m=std,
                       valid=valid, map_hash=map_hash,
                       params_hash=params_hash or table_params_hash(params),
                       height_inflate_std=params.tables.height_inflate_std)


class StandInAutopilot:
    """A minimal MAVLink autopilot on 127.0.0.1 (real pymavlink, real UDP) for the preflight
    tests until/unless the SITL emulator is used: HEARTBEAT at 4 Hz, PARAM_VALUE for
    PARAM_REQUEST_READ, AUTOPILOT_VERSION for MAV_CMD_REQUEST_MESSAGE. Listens (udpin) and
    answers whoever sent last, like the emulator."""

    ARDUPILOT_PARAMS: ClassVar[dict[str, float]] = {"GUIDED_TIMEOUT": 3.0, "AIRSPEED_MIN": 10.0, "AIRSPEED_MAX": 30.0,
                        "ROLL_LIMIT_DEG": 55.0}
    PX4_PARAMS: ClassVar[dict[str, float]] = {"COM_OF_LOSS_T": 1.0}

    def __init__(self, kind: str = "ardupilot", params: dict[str, float] | None = None,
                 version: tuple[int, int, int] = (4, 6, 0), vehicle_type: int | None = None,
                 answer_version: bool = True, pty: bool = False) -> None:
        import threading

        from pymavlink import mavutil

        self.m = mavutil.mavlink
        self.kind = kind
        self.port = free_udp_port()
        default = self.ARDUPILOT_PARAMS if kind == "ardupilot" else self.PX4_PARAMS
        self.params = dict(default if params is None else params)
        self.version = version
        self.vehicle_type = self.m.MAV_TYPE_FIXED_WING if vehicle_type is None else vehicle_type
        self.answer_version = answer_version
        self.serial_path = ""
        if pty:  # a pseudo-terminal: the companion opens the slave side like a UART
            self.conn: Any = _PtyConn(self.m)
            self.serial_path = self.conn.slave_path
        else:
            self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{self.port}",
                                                   source_system=1, source_component=1,
                                                   dialect="ardupilotmega")
        self._stop = threading.Event()
        self._th = threading.Thread(target=self._run, daemon=True)
        self.requests: list[str] = []

    @property
    def url(self) -> str:
        if self.serial_path:
            return f"{self.serial_path},57600"
        return f"udpout:127.0.0.1:{self.port}"

    def __enter__(self) -> StandInAutopilot:
        self._th.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._th.join(5.0)
        self.conn.close()

    def _run(self) -> None:
        import time

        m = self.m
        ap = m.MAV_AUTOPILOT_ARDUPILOTMEGA if self.kind == "ardupilot" else m.MAV_AUTOPILOT_PX4
        last_hb = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            peer = bool(getattr(self.conn, "clients", None))
            if peer and now - last_hb > 0.25:
                last_hb = now
                self.conn.mav.heartbeat_send(self.vehicle_type, ap, 0, 0, m.MAV_STATE_STANDBY)
            msg = self.conn.recv_match(blocking=True, timeout=0.05)
            if msg is None:
                continue
            t = msg.get_type()
            if t == "PARAM_REQUEST_READ":
                name = msg.param_id
                self.requests.append(name)
                if name in self.params:
                    self.conn.mav.param_value_send(name.encode(), float(self.params[name]),
                                                   m.MAV_PARAM_TYPE_REAL32, len(self.params), 0)
            elif t == "COMMAND_LONG" and msg.command == m.MAV_CMD_REQUEST_MESSAGE:
                self.requests.append(f"REQUEST_MESSAGE {int(msg.param1)}")
                if int(msg.param1) == m.MAVLINK_MSG_ID_AUTOPILOT_VERSION and self.answer_version:
                    a, b, c = self.version
                    sw = (a << 24) | (b << 16) | (c << 8) | 255
                    self.conn.mav.autopilot_version_send(0, sw, 0, 0, 0, b"\0" * 8, b"\0" * 8,
                                                         b"\0" * 8, 0, 0, 0)
                self.conn.mav.command_ack_send(msg.command, m.MAV_RESULT_ACCEPTED)


class _PtyConn:
    """The autopilot's end of a pseudo-terminal pair, speaking MAVLink with pymavlink's codec
    (the companion's end is the slave device, opened through pyserial like /dev/serial0)."""

    def __init__(self, mavlink: Any) -> None:
        import collections
        import os
        import tty

        self.master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no echo, no line discipline before pyserial opens it
        self.slave_path = os.ttyname(self._slave)
        self.mav = mavlink.MAVLink(self, srcSystem=1, srcComponent=1)
        self._queue: collections.deque[Any] = collections.deque()
        self.clients: set[int] = set()

    def write(self, buf: bytes) -> None:
        import os

        os.write(self.master, bytes(buf))

    def recv_match(self, blocking: bool = True, timeout: float = 0.05) -> Any:
        import os
        import select

        if not self._queue:
            ready, _, _ = select.select([self.master], [], [], timeout if blocking else 0)
            if ready:
                try:
                    data = os.read(self.master, 4096)
                except OSError:
                    return None
                for msg in self.mav.parse_buffer(data) or []:
                    self._queue.append(msg)
                    self.clients.add(1)
        return self._queue.popleft() if self._queue else None

    def close(self) -> None:
        import contextlib
        import os

        for fd in (self.master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)


def read_env_file(path: Path) -> dict[str, str]:
    """KEY=VALUE lines of an EnvironmentFile (comments and blanks skipped)."""
    return dict(ln.split("=", 1) for ln in path.read_text().splitlines()
                if ln.strip() and not ln.lstrip().startswith("#"))


def expand_exec(line: str, env: dict[str, str]) -> list[str]:
    """An Exec*= command line as systemd expands it: ``${VAR}`` is one word, ``$VAR`` is
    split on white space (an empty one gives no word)."""
    import re
    import shlex

    words: list[str] = []
    for w in shlex.split(line):
        m = re.fullmatch(r"\$\{([A-Z_]+)\}", w)
        if m:
            words.append(env[m.group(1)])
        elif re.fullmatch(r"\$[A-Z_]+", w):
            words.extend(env[w[1:]].split())
        else:
            words.append(w)
    return words


def zone_set(seq: int, stamp_s: float, *names: str) -> bytes:
    """A GCS no-fly zone set payload: one 10 m zone per name, 50 m apart."""
    from companion import messages as m
    from companion.guidance import NoFlyZone
    from companion.no_fly import NoFlyZones

    return m.encode_no_fly(m.NoFlyMsg(seq, stamp_s, NoFlyZones(
        "t", names, tuple(NoFlyZone(50.0 * i, 0.0, 10.0) for i in range(len(names))))))


# --- the ground's queryables and the relay point through a router (security tests) -----
def ground_services(options_for: Callable[[str], Any], tmp: Path, params: Any) -> tuple[Any, list[str]]:
    """The GCS serves an orbit table (``relay-gcs table-serve``'s TableServer) and publishes a
    relay point; a rogue declares a queryable on the same table key (answering junk) and
    publishes its own relay point. uav1's board fetches the table (the real table_fetch) and
    listens to the relay point. Returns (the fetch result or the exception, the relay point
    routes seen). ``options_for(user)``: that user's client options for the router."""
    from companion.table_fetch import TableFetchError, fetch_table, key_table
    from companion.zenoh_session import open_session
    from gcs_bridge.relay_point import RelayPoint, encode_relay_point, key_relay_point
    from gcs_bridge.table_server import serve_table

    src = make_table(tmp / "gcs.table", params)
    sessions = {u: open_session(options_for(u)) for u in ("gcs", "rogue", "uav1")}
    seen: list[str] = []
    try:
        sessions["uav1"].declare_subscriber(key_relay_point("demo"),
                                            lambda s: seen.append(_route_of(s.payload.to_bytes())))
        rogue_q = sessions["rogue"].declare_queryable(
            key_table("demo") + "/**", lambda q: q.reply(q.key_expr, b"junk"))
        with serve_table(sessions["gcs"], "demo", src, chunk_bytes=16 * 1024):
            time.sleep(0.4)
            try:
                res: Any = fetch_table(sessions["uav1"], "demo", tmp / "board.table", timeout_s=3.0)
            except TableFetchError as exc:
                res = exc
            for who in ("rogue", "gcs"):
                rp = RelayPoint(100.0, 50.0, 60.0, 45.0, 0.8, (0.0, 0.0, 10.0), who)
                sessions[who].put(key_relay_point("demo"), encode_relay_point(rp))
            wait_for(lambda: "gcs" in seen)
            time.sleep(0.3)
        rogue_q.undeclare()
        return res, seen
    finally:
        for s in sessions.values():
            s.close()


def _route_of(payload: bytes) -> str:
    import json

    return str(json.loads(payload)["route"])
