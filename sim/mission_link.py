"""The mission's operator link to one vehicle: a MAVLink TCP client (what QGroundControl or
Mission Planner would be), recording a .tlog of everything the vehicle sends, and doing what
the operator does in the paper's mission: put a following UAV under companion control
(ArduPlane: GUIDED; PX4: OFFBOARD once the companion's setpoints stream) and send the relay
UAV to its loiter point (DO_REPOSITION).
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

from pymavlink import mavutil

from companion.frames import GeoOrigin

mav = mavutil.mavlink

ARDU_GUIDED = 15
PX4_OFFBOARD_MAIN = 6
GCS_SYSID, GCS_COMPID = 255, 190


class OperatorLink:
    """Context manager; ``start()`` runs the reader in a thread."""

    def __init__(self, name: str, tcp_port: int, sysid: int, tlog_path: Path) -> None:
        self.name = name
        self.sysid = sysid
        self.conn: Any = mavutil.mavlink_connection(
            f"tcp:127.0.0.1:{tcp_port}", source_system=GCS_SYSID, source_component=GCS_COMPID,
            dialect="ardupilotmega", autoreconnect=False)
        self.conn.setup_logfile(str(tlog_path), mode="wb")
        self.mode = ""
        self.autopilot: int | None = None
        self.custom_mode: int | None = None
        self.boot_s = 0.0
        self.statustexts: deque[str] = deque(maxlen=200)
        self.acks: deque[tuple[int, int]] = deque(maxlen=200)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._last_hb = 0.0
        self._pos: tuple[int, int, int, int] | None = None  # GLOBAL_POSITION_INT lat, lon, vx, vy
        self._parking: tuple[GeoOrigin, float, float, float, bool, float] | None = None

    def __enter__(self) -> OperatorLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name=f"op-{self.name}", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        with contextlib.suppress(Exception):
            self.conn.close()

    # --- reading -------------------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop.is_set():
            now = time.monotonic()
            if now - self._last_hb >= 1.0:  # a GCS heartbeat, as every ground station sends
                self._last_hb = now
                with self._lock, contextlib.suppress(OSError):
                    self.conn.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID,
                                                 0, 0, mav.MAV_STATE_ACTIVE)
            if getattr(self.conn, "port", None) is None:  # the vehicle closed the link
                return
            try:
                msg = self.conn.recv_match(blocking=True, timeout=0.2)
            except (OSError, ValueError):
                if self._stop.wait(0.2):
                    return
                continue
            if msg is None or msg.get_srcSystem() != self.sysid:
                continue
            kind = msg.get_type()
            if kind == "HEARTBEAT" and msg.get_srcComponent() == 1:
                self.autopilot = int(msg.autopilot)
                self.custom_mode = int(msg.custom_mode)
                with contextlib.suppress(Exception):
                    self.mode = str(mavutil.mode_string_v10(msg))
            elif kind == "GLOBAL_POSITION_INT":
                self._pos = (int(msg.lat), int(msg.lon), int(msg.vx), int(msg.vy))
            elif kind == "STATUSTEXT":
                self.statustexts.append(str(msg.text))
            elif kind == "COMMAND_ACK":
                self.acks.append((int(msg.command), int(msg.result)))
            elif kind == "SYSTEM_TIME":
                self.boot_s = msg.time_boot_ms / 1000.0

    # --- operator actions ----------------------------------------------------------------
    @property
    def is_px4(self) -> bool:
        return bool(self.autopilot == mav.MAV_AUTOPILOT_PX4)

    def in_companion_mode(self) -> bool:
        if self.custom_mode is None:
            return False
        if self.is_px4:
            return (self.custom_mode >> 16) & 0xFF == PX4_OFFBOARD_MAIN
        return self.custom_mode == ARDU_GUIDED

    def command_long(self, command: int, *params: float) -> None:
        p = [*params, *([0.0] * (7 - len(params)))]
        with self._lock:
            self.conn.mav.command_long_send(self.sysid, 1, command, 0, *p)

    def parked(self, tol_m: float = 10.0, give_up_s: float = 20.0) -> bool:
        """On the parking orbit of the last ``reposition`` (within ``tol_m`` of its radius,
        circling its way), or ``give_up_s`` wall seconds after it; True without one."""
        if self._parking is None:
            return True
        origin, x0, y0, radius, ccw, since = self._parking
        if time.monotonic() - since > give_up_s:
            return True
        pos = self._pos
        if pos is None:
            return False
        x, y, _ = (float(c) for c in origin.mavlink_to_enu(pos[0], pos[1], 0))
        rx, ry = x - x0, y - y0
        ve, vn = pos[3] / 100.0, pos[2] / 100.0
        turning_ccw = rx * vn - ry * ve > 0.0
        return abs(math.hypot(rx, ry) - radius) <= tol_m and turning_ccw == ccw

    def request_companion_mode(self) -> None:
        """GUIDED (ArduPlane) or OFFBOARD (PX4): the operator hands control to the companion,
        once the UAV flies its parking orbit (a PX4 reverses from its clockwise Hold)."""
        if not self.parked():
            return
        flag = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.is_px4:
            self.command_long(mav.MAV_CMD_DO_SET_MODE, flag, PX4_OFFBOARD_MAIN, 0)
        else:
            self.command_long(mav.MAV_CMD_DO_SET_MODE, flag, ARDU_GUIDED)

    def reposition(self, origin: GeoOrigin, x_m: float, y_m: float, height_m: float,
                   radius_m: float, ccw: bool = False) -> None:
        """DO_REPOSITION (COMMAND_INT, change-mode flag): loiter at a local-frame point
        (``ccw``: counter-clockwise, as the followers fly their orbits)."""
        lat_e7, lon_e7, _ = origin.enu_to_mavlink((x_m, y_m, 0.0))
        self._parking = (origin, x_m, y_m, radius_m, ccw, time.monotonic())
        t_end = time.monotonic() + 10.0  # the command depends on the autopilot: its heartbeat
        while self.autopilot is None and time.monotonic() < t_end and not self._stop.is_set():
            time.sleep(0.05)
        if self.is_px4:
            # PX4 takes no loiter direction from DO_REPOSITION (param4 is a yaw, the loiter
            # is clockwise); fixed-wing DO_ORBIT is a loiter, radius < 0 = counter-clockwise
            with self._lock:
                self.conn.mav.command_int_send(
                    self.sysid, 1, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mav.MAV_CMD_DO_ORBIT,
                    0, 0, -float(radius_m) if ccw else float(radius_m), math.nan, math.nan,
                    math.nan, lat_e7, lon_e7, float(height_m))
            return
        with self._lock:
            self.conn.mav.command_int_send(
                self.sysid, 1, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mav.MAV_CMD_DO_REPOSITION,
                0, 0, -1.0, float(mav.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE), float(radius_m),
                -1.0 if ccw else 0.0,
                lat_e7, lon_e7, float(height_m))
