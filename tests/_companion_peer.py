"""A small scripted autopilot peer over real UDP on 127.0.0.1 (pymavlink), for the companion's
MAVLink tests: it listens like the emulator (udpin), sends the telemetry it is told to, and
ACKs commands with the results it is told to."""

from __future__ import annotations

import math
import socket
import threading
import time
from dataclasses import dataclass, field
from typing import Any

from pymavlink import mavutil

from companion.frames import GeoOrigin, course_to_heading_deg

mav = mavutil.mavlink
ORIGIN = GeoOrigin(51.9100, 4.4500, 0.0)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class PeerState:
    autopilot: int = mav.MAV_AUTOPILOT_ARDUPILOTMEGA
    custom_mode: int = 15  # GUIDED
    armed: bool = True
    x_m: float = 0.0
    y_m: float = 0.0
    z_m: float = 100.0
    vx_m_s: float = 20.0  # east
    vy_m_s: float = 0.0
    airspeed_m_s: float = 20.0
    roll_rad: float = 0.0
    time_boot_ms: int = 1000
    ack_results: dict[int, int] = field(default_factory=dict)


class ScriptedAutopilot:
    """Autopilot side of a UDP link. ``send_telemetry()`` sends one burst; ``poll()`` reads
    and ACKs. Use as a context manager."""

    def __init__(self, port: int, sysid: int = 1) -> None:
        self.port = port
        self.sysid = sysid
        self.st = PeerState()
        self.received: list[Any] = []
        self._conn: Any = None
        self._lock = threading.Lock()

    def __enter__(self) -> ScriptedAutopilot:
        self._conn = mavutil.mavlink_connection(
            f"udpin:127.0.0.1:{self.port}", source_system=self.sysid, source_component=1,
            dialect="ardupilotmega")
        return self

    def __exit__(self, *exc: object) -> None:
        self._conn.close()

    @property
    def mav(self) -> Any:
        return self._conn.mav

    def poll(self, timeout_s: float = 0.2, until: Any = None) -> list[Any]:
        """Receive for up to timeout_s (or until ``until(msg)`` is true); ACK commands."""
        got: list[Any] = []
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            msg = self._conn.recv_match(blocking=True, timeout=0.02)
            if msg is None:
                continue
            if msg.get_type() == "BAD_DATA":
                continue
            got.append(msg)
            with self._lock:
                self.received.append(msg)
            if msg.get_type() in ("COMMAND_INT", "COMMAND_LONG"):
                res = self.st.ack_results.get(msg.command, mav.MAV_RESULT_ACCEPTED)
                self.mav.command_ack_send(msg.command, res)
            if until is not None and until(msg):
                break
        return got

    def wait_connected(self, timeout_s: float = 5.0) -> None:
        """Wait for the companion's first packet (udpin replies to whoever sent last)."""
        got = self.poll(timeout_s, until=lambda m: m.get_type() == "HEARTBEAT")
        assert any(m.get_type() == "HEARTBEAT" for m in got), "companion never sent a heartbeat"

    def of_type(self, kind: str) -> list[Any]:
        with self._lock:
            return [m for m in self.received if m.get_type() == kind]

    def send_heartbeat(self) -> None:
        st = self.st
        base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (
            mav.MAV_MODE_FLAG_SAFETY_ARMED if st.armed else 0)
        self.mav.heartbeat_send(mav.MAV_TYPE_FIXED_WING, st.autopilot, base, st.custom_mode,
                                mav.MAV_STATE_ACTIVE)

    def send_telemetry(self, dt_s: float = 0.1, heartbeat: bool = True) -> None:
        st = self.st
        st.time_boot_ms += int(dt_s * 1000)
        if heartbeat:
            self.send_heartbeat()
        lat, lon, alt = ORIGIN.enu_to_mavlink((st.x_m, st.y_m, st.z_m))
        chi = math.atan2(st.vy_m_s, st.vx_m_s)
        hdg = course_to_heading_deg(chi)
        self.mav.global_position_int_send(
            st.time_boot_ms, lat, lon, alt, int(st.z_m * 1000), int(st.vy_m_s * 100),
            int(st.vx_m_s * 100), 0, int(hdg * 100))
        yaw = math.radians(hdg)
        yaw = yaw - 2 * math.pi if yaw > math.pi else yaw
        self.mav.attitude_send(st.time_boot_ms, st.roll_rad, 0.02, yaw, 0.0, 0.0, 0.0)
        self.mav.vfr_hud_send(st.airspeed_m_s, math.hypot(st.vx_m_s, st.vy_m_s), int(hdg), 50,
                              st.z_m, 0.0)
        self.mav.system_time_send(int(time.time() * 1e6), st.time_boot_ms)

    def advance(self, dt_s: float) -> None:
        """Fly straight for dt_s at the current velocity."""
        self.st.x_m += self.st.vx_m_s * dt_s
        self.st.y_m += self.st.vy_m_s * dt_s


def make_table(path, origin: GeoOrigin = ORIGIN, *, x0=-600.0, y0=-600.0, size_m=2400.0,
               step_m=20.0, offset=(0.0, 30.0), height_m=80.0, masked_x_above=None):
    """A tiny synthetic orbit table (orbit centre = convoy + offset, constant height), written
    with the tables engineer's writer; ``masked_x_above`` masks cells east of that x."""
    import numpy as np

    from companion.orbit_table import GridSpec, write_table

    n = int(size_m / step_m) + 1
    grid = GridSpec(x0, y0, step_m, n, n)
    off = np.broadcast_to(np.array(offset, dtype=float), (n, n, 2)).copy()
    h = np.full((n, n), height_m)
    valid = np.ones((n, n), dtype=bool)
    if masked_x_above is not None:
        xs, _ = grid.node_xy()
        valid[:, xs > masked_x_above] = False
    return write_table(path, grid=grid, centre_offset_m=off, height_m=h,
                       height_std_m=np.zeros((n, n)), valid=valid, map_hash="test-map",
                       params_hash="test-params", height_inflate_std=0.0,
                       meta={"origin": {"lat_deg": origin.lat_deg, "lon_deg": origin.lon_deg,
                                        "alt_m": origin.alt_m}})
