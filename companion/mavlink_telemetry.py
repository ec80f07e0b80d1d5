"""Validate and decode autopilot telemetry into one VehicleState (no sockets here).

Used by :mod:`companion.mavlink_link`. Each message is checked field by field; a bad one is
counted under a stable kind ("bad_data", "unknown_system", "nan", "out_of_range", "no_fix",
"unsupported_autopilot", ...), logged once per kind, and dropped.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from typing import Any

from pymavlink import mavutil

from companion.datatypes import VehicleState
from companion.drop_counter import DropCounters
from companion.frames import (
    GeoOrigin,
    course_and_path_angle,
    heading_deg_to_course,
    ned_cm_s_to_enu_m_s,
    wrap_pi_scalar,
)

log = logging.getLogger("companion.mavlink")
mav = mavutil.mavlink

ARDUPILOT = "ardupilot"
PX4 = "px4"
MAX_RANGE_M = 200_000.0  # a position this far from the map origin is not our mission
MAX_SPEED_M_S = 150.0

# ArduPlane custom modes (mavutil.mode_mapping_apm) and PX4 main/sub modes.
_APM_MODES: dict[int, str] = dict(mavutil.mode_mapping_apm)
_PX4_MAIN = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD",
             7: "STABILIZED", 8: "RATTITUDE"}
_PX4_AUTO = {1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND"}


def px4_mode_name(custom_mode: int) -> str:
    main = (custom_mode >> 16) & 0xFF
    sub = (custom_mode >> 24) & 0xFF
    name = _PX4_MAIN.get(main, f"MAIN{main}")
    if main == 4:
        return f"AUTO.{_PX4_AUTO.get(sub, f'SUB{sub}')}"
    return name


def px4_custom_mode(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


def ardupilot_mode_name(custom_mode: int) -> str:
    return _APM_MODES.get(custom_mode, f"MODE{custom_mode}")


def _finite(*vals: float) -> bool:
    return all(isinstance(v, int | float) and math.isfinite(v) for v in vals)


class TelemetryDecoder(DropCounters):
    def __init__(
        self,
        *,
        origin: GeoOrigin,
        target_system: int | None,
        now: Callable[[], float],
        on_time: Callable[[float], None] | None = None,
        use_telemetry_time: bool = False,
    ) -> None:
        self.origin = origin
        self.target_system = target_system
        self.target_component = 1
        self._fixed_target = target_system is not None
        self._now = now
        self._on_time = on_time
        self._use_tt = use_telemetry_time
        self._init_drops("MAVLink", log)
        self.autopilot = ""
        self.vehicle_type = 0
        self.mode = ""
        self.custom_mode = 0
        self.armed = False
        self.acks: dict[int, tuple[int, float]] = {}
        self.statustexts: list[str] = []
        self._pos: tuple[float, Any, Any] | None = None  # stamp, enu, vel_enu
        self._att: tuple[float, float, float, float] | None = None  # stamp, roll, pitch, yaw
        self._air: tuple[float, float] | None = None  # stamp, airspeed
        self._prev_course: tuple[float, float, float] | None = None  # stamp, chi, gamma
        self._rates = (0.0, 0.0)


    # --- time -----------------------------------------------------------------------------
    def _stamp(self, time_boot_ms: int | None) -> float:
        if self._use_tt and time_boot_ms is not None:
            t = time_boot_ms / 1000.0
            if self._on_time is not None:
                self._on_time(t)
            return t
        return self._now()

    # --- dispatch -------------------------------------------------------------------------
    def handle(self, msg: Any) -> str:
        """Decode one message; returns what it was ("heartbeat", "position", ..., "dropped")."""
        kind = msg.get_type()
        if kind == "BAD_DATA":
            reason = str(getattr(msg, "reason", ""))
            self.count("bad_signature" if "signature" in reason else "bad_data", reason)
            return "dropped"
        src_sys, src_comp = msg.get_srcSystem(), msg.get_srcComponent()
        if kind == "HEARTBEAT" and self.target_system is None and src_comp != 191:
            ap = getattr(msg, "autopilot", mav.MAV_AUTOPILOT_INVALID)
            if ap != mav.MAV_AUTOPILOT_INVALID:
                self.target_system = src_sys  # the first autopilot heard is ours
                self.target_component = src_comp
        if self.target_system is None:  # nothing is trusted before the autopilot's heartbeat
            self.count("before_heartbeat", quiet=True)
            return "dropped"
        if src_sys != self.target_system or src_comp != self.target_component:
            self.count("unknown_system", f"{kind} from {src_sys}/{src_comp}")
            return "dropped"
        handler = _HANDLERS.get(kind)
        if handler is None:
            return "ignored"
        try:
            return handler(self, msg)
        except (AttributeError, TypeError, ValueError, OverflowError) as exc:
            self.count("garbage", f"{kind}: {exc}")
            return "dropped"

    def _heartbeat(self, msg: Any) -> str:
        ap, typ = int(msg.autopilot), int(msg.type)
        if ap == mav.MAV_AUTOPILOT_ARDUPILOTMEGA:
            name, mode = ARDUPILOT, ardupilot_mode_name(int(msg.custom_mode))
        elif ap == mav.MAV_AUTOPILOT_PX4:
            name, mode = PX4, px4_mode_name(int(msg.custom_mode))
        else:
            self.count("unsupported_autopilot", f"autopilot {ap}")
            return "dropped"
        if self.autopilot and name != self.autopilot:
            self.count("autopilot_changed", f"{self.autopilot} -> {name}")
        self.autopilot, self.vehicle_type = name, typ
        self.mode, self.custom_mode = mode, int(msg.custom_mode)
        self.armed = bool(int(msg.base_mode) & mav.MAV_MODE_FLAG_SAFETY_ARMED)
        return "heartbeat"

    def _global_position(self, msg: Any) -> str:
        lat, lon, alt = int(msg.lat), int(msg.lon), int(msg.alt)
        if lat == 0 and lon == 0:
            self.count("no_fix", "lat = lon = 0")
            return "dropped"
        if abs(lat) > 900_000_000 or abs(lon) > 1_800_000_000 or not -1e6 <= alt <= 2e7:
            self.count("out_of_range", f"GLOBAL_POSITION_INT {lat} {lon} {alt}")
            return "dropped"
        enu = self.origin.mavlink_to_enu(lat, lon, alt)
        vel = ned_cm_s_to_enu_m_s(int(msg.vx), int(msg.vy), int(msg.vz))
        if not _finite(*enu.tolist(), *vel.tolist()):
            self.count("nan", "GLOBAL_POSITION_INT")
            return "dropped"
        if math.hypot(float(enu[0]), float(enu[1])) > MAX_RANGE_M or float(
            abs(vel).max()) > MAX_SPEED_M_S:
            self.count("out_of_range", "GLOBAL_POSITION_INT far from the origin or too fast")
            return "dropped"
        stamp = self._stamp(int(msg.time_boot_ms))
        chi, gamma = course_and_path_angle(vel)
        if math.hypot(float(vel[0]), float(vel[1])) < 2.0 and self._att is not None:
            chi = self._att[3]  # hardly moving: the course is the heading
        prev = self._prev_course
        if prev is not None and stamp - prev[0] >= 0.05:
            dt = stamp - prev[0]
            w_chi = wrap_pi_scalar(chi - prev[1]) / dt
            w_gam = (gamma - prev[2]) / dt
            if dt <= 2.0:  # a low-pass against GPS jitter; a gap restarts it
                a = min(1.0, dt / 0.4)
                w_chi = (1 - a) * self._rates[0] + a * w_chi
                w_gam = (1 - a) * self._rates[1] + a * w_gam
            self._rates = (w_chi, w_gam)
            self._prev_course = (stamp, chi, gamma)
        elif prev is None or stamp < prev[0]:
            self._prev_course = (stamp, chi, gamma)
        self._pos = (stamp, enu, vel)
        return "position"

    def _attitude(self, msg: Any) -> str:
        r, p, y = float(msg.roll), float(msg.pitch), float(msg.yaw)
        rates = (float(msg.rollspeed), float(msg.pitchspeed), float(msg.yawspeed))
        if not _finite(r, p, y, *rates):
            self.count("nan", "ATTITUDE")
            return "dropped"
        if abs(r) > math.pi + 0.01 or abs(p) > math.pi / 2 + 0.01 or abs(y) > 2 * math.pi + 0.01 \
                or max(abs(v) for v in rates) > 20.0:
            self.count("out_of_range", f"ATTITUDE {r:.2f} {p:.2f} {y:.2f}")
            return "dropped"
        stamp = self._stamp(int(msg.time_boot_ms))
        self._att = (stamp, r, p, heading_deg_to_course(math.degrees(y)))
        return "attitude"

    def _vfr_hud(self, msg: Any) -> str:
        a = float(msg.airspeed)
        if not _finite(a, float(msg.groundspeed), float(msg.climb)):
            self.count("nan", "VFR_HUD")
            return "dropped"
        if not 0.0 <= a <= MAX_SPEED_M_S:
            self.count("out_of_range", f"VFR_HUD airspeed {a}")
            return "dropped"
        self._air = (self._now(), a)
        return "airspeed"

    def _system_time(self, msg: Any) -> str:
        self._stamp(int(msg.time_boot_ms))
        return "time"

    def _ack(self, msg: Any) -> str:
        self.acks[int(msg.command)] = (int(msg.result), self._now())
        return "ack"

    def _statustext(self, msg: Any) -> str:
        raw = msg.text
        if not isinstance(raw, str | bytes | bytearray):  # bytes(int) would allocate int bytes
            raise TypeError(f"STATUSTEXT text of type {type(raw).__name__}")
        text = raw if isinstance(raw, str) else bytes(raw[:50]).decode("ascii", "replace")
        self.statustexts = [*self.statustexts[-19:], text.rstrip("\x00")]
        return "statustext"

    # --- the state ------------------------------------------------------------------------
    def state(self, max_age_s: float) -> VehicleState | None:
        pos, att, air = self._pos, self._att, self._air
        if pos is None or att is None or air is None or not self.autopilot:
            return None
        stamp, enu, vel = pos
        now = self._now()
        if now - stamp > max_age_s or now - att[0] > max_age_s or now - air[0] > max_age_s:
            return None
        chi, gamma = course_and_path_angle(vel)
        if math.hypot(float(vel[0]), float(vel[1])) < 2.0:
            chi = att[3]
        return VehicleState(
            stamp_s=stamp,
            x_m=float(enu[0]),
            y_m=float(enu[1]),
            z_m=float(enu[2]),
            chi_rad=chi,
            gamma_rad=gamma,
            airspeed_m_s=air[1],
            turn_rate_rad_s=self._rates[0],
            path_angle_rate_rad_s=self._rates[1],
            bank_rad=att[1],
            ground_speed_m_s=math.hypot(float(vel[0]), float(vel[1])),
            mode=self.mode,
            armed=self.armed,
        )


_HANDLERS: dict[str, Callable[[TelemetryDecoder, Any], str]] = {
    "HEARTBEAT": TelemetryDecoder._heartbeat,
    "GLOBAL_POSITION_INT": TelemetryDecoder._global_position,
    "ATTITUDE": TelemetryDecoder._attitude,
    "VFR_HUD": TelemetryDecoder._vfr_hud,
    "SYSTEM_TIME": TelemetryDecoder._system_time,
    "COMMAND_ACK": TelemetryDecoder._ack,
    "STATUSTEXT": TelemetryDecoder._statustext,
}
