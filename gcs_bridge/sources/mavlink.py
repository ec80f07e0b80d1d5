"""A convoy vehicle's live position from MAVLink GLOBAL_POSITION_INT.

The convoy's own autopilot (ArduRover, PX4 rover) or a tracker sends GLOBAL_POSITION_INT;
this source reads it through pymavlink from any connection string pymavlink accepts
(``udpin:127.0.0.1:14560``, ``tcp:127.0.0.1:5770``, ``/dev/ttyACM0``...). It identifies
itself as a GCS-side component (sysid 254, MAV_COMP_ID_MISSIONPLANNER), sends a heartbeat
each second so links that need a first packet (udpout, tcp) start to flow, and asks once
for GLOBAL_POSITION_INT at the wanted rate (MAV_CMD_SET_MESSAGE_INTERVAL).

Lost fix: a GPS_RAW_INT with fix_type < 2 (no fix) flags every position until a fix is
back; a GLOBAL_POSITION_INT with lat = lon = 0 (what autopilots send before a fix) is
flagged too. Jumps faster than a vehicle drives are flagged by the JumpGuard. Fixes are
stamped with the mission clock at receipt.
"""

from __future__ import annotations

import time
from collections import Counter
from typing import Any

from pymavlink import mavutil

from companion.frames import GeoOrigin
from companion.messages import TrackPoint
from gcs_bridge.routes import MAX_CONVOY_SPEED_M_S
from gcs_bridge.sources.base import Fix, JumpGuard

GCS_SYSID = 254
GCS_COMPID = 190  # MAV_COMP_ID_MISSIONPLANNER
MAX_MSGS_PER_POLL = 500


class MavlinkSource:
    def __init__(self, conn: str, origin: GeoOrigin, *, sysid: int | None = None,
                 rate_hz: float = 5.0, max_speed_m_s: float = MAX_CONVOY_SPEED_M_S) -> None:
        self.name = f"mavlink:{conn}"
        self.origin = origin
        self.sysid = sysid
        self.rate_hz = rate_hz
        self.counters: Counter[str] = Counter()
        self.guard = JumpGuard(max_speed_m_s)
        self._gps_lost: str = ""
        self._asked = False
        self._last_hb_wall = 0.0
        self._m: Any = mavutil.mavlink_connection(
            conn, source_system=GCS_SYSID, source_component=GCS_COMPID, autoreconnect=True
        )

    def _heartbeat(self) -> None:
        now = time.monotonic()
        if now - self._last_hb_wall < 1.0:
            return
        self._last_hb_wall = now
        try:
            self._m.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS,
                                       mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        except OSError:  # udpin before anyone has sent: nowhere to send yet
            self.counters["send_failed"] += 1

    def _ask_rate(self, sysid: int, compid: int) -> None:
        self._asked = True
        self._m.mav.command_long_send(
            sysid, compid, mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
            mavutil.mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 1e6 / self.rate_hz, 0, 0, 0, 0, 0,
        )

    def poll(self, now_s: float) -> list[Fix]:
        self._heartbeat()
        out: list[Fix] = []
        for _ in range(MAX_MSGS_PER_POLL):
            msg = self._m.recv_match(blocking=False)
            if msg is None:
                break
            kind = msg.get_type()
            if kind == "BAD_DATA":
                self.counters["bad_data"] += 1
                continue
            src = msg.get_srcSystem()
            if self.sysid is not None and src != self.sysid:
                continue
            if kind == "HEARTBEAT" and not self._asked and msg.type != mavutil.mavlink.MAV_TYPE_GCS:
                self._ask_rate(src, msg.get_srcComponent())
            elif kind == "GPS_RAW_INT":
                self._gps_lost = "" if msg.fix_type >= 2 else (
                    f"GPS fix lost (GPS_RAW_INT fix_type {msg.fix_type})")
            elif kind == "GLOBAL_POSITION_INT":
                out.append(self._fix(msg, now_s))
        return out

    def _fix(self, msg: Any, now_s: float) -> Fix:
        self.counters["GLOBAL_POSITION_INT"] += 1
        if self._gps_lost:
            self.counters["no_fix"] += 1
            return Fix(now_s, 0.0, 0.0, False, self._gps_lost)
        if msg.lat == 0 and msg.lon == 0:
            self.counters["no_fix"] += 1
            return Fix(now_s, 0.0, 0.0, False, "no position yet (lat = lon = 0)")
        if abs(msg.lat) > 900_000_000 or abs(msg.lon) > 1_800_000_000:
            self.counters["bad_position"] += 1
            return Fix(now_s, 0.0, 0.0, False, "latitude/longitude out of range")
        e = self.origin.mavlink_to_enu(msg.lat, msg.lon, msg.alt)
        fix = self.guard.check(Fix(now_s, float(e[0]), float(e[1])))
        if not fix.fix_ok:
            self.counters["jump"] += 1
        return fix

    def planned(self, now_s: float, horizon_s: float, step_s: float) -> list[TrackPoint]:
        return []

    def close(self) -> None:
        self._m.close()

    def __enter__(self) -> MavlinkSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
