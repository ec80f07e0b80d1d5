"""PX4 fixed-wing personality: custom_mode = main << 16 | sub << 24, arming, runway takeoff
ending in AUTO.LOITER, and OFFBOARD with attitude (+thrust) and position(+velocity)
setpoints, entered only while a setpoint stream runs, left for AUTO.RTL when the stream
stops for COM_OF_LOSS_T (no STATUSTEXT), as measured on real PX4 SITL (SIH airplane).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav

from sim.autopilot.core import (
    Cmd,
    LoiterTarget,
    Vehicle,
    clamp_airspeed,
    cmd_from,
    euler_from_quaternion,
    ip,
)
from sim.autopilot.loops import Demand, clip, wrap_pi
from sim.fdm import FdmState

MANUAL, ALTCTL, POSCTL, AUTO, ACRO, OFFBOARD, STABILIZED = 1, 2, 3, 4, 5, 6, 7
SUB_READY, SUB_TAKEOFF, SUB_LOITER, SUB_MISSION, SUB_RTL, SUB_LAND = 1, 2, 3, 4, 5, 6


def px4_mode(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


AUTO_TAKEOFF = px4_mode(AUTO, SUB_TAKEOFF)
AUTO_LOITER = px4_mode(AUTO, SUB_LOITER)
AUTO_RTL = px4_mode(AUTO, SUB_RTL)
AUTO_MISSION = px4_mode(AUTO, SUB_MISSION)
MODE_OFFBOARD = px4_mode(OFFBOARD)
_MAIN_NAMES = {MANUAL: "MANUAL", ALTCTL: "ALTCTL", POSCTL: "POSCTL", AUTO: "AUTO",
               ACRO: "ACRO", OFFBOARD: "OFFBOARD", STABILIZED: "STABILIZED"}
_SUB_NAMES = {SUB_READY: "READY", SUB_TAKEOFF: "TAKEOFF", SUB_LOITER: "LOITER",
              SUB_MISSION: "MISSION", SUB_RTL: "RTL", SUB_LAND: "LAND"}

ACCEPTED: int = int(mav.MAV_RESULT_ACCEPTED)
TEMP_REJECTED: int = int(mav.MAV_RESULT_TEMPORARILY_REJECTED)
DENIED: int = int(mav.MAV_RESULT_DENIED)
UNSUPPORTED: int = int(mav.MAV_RESULT_UNSUPPORTED)
FAILED: int = int(mav.MAV_RESULT_FAILED)

# Stock PX4 (1.14-1.15 parameter reference) except the airframe's speeds: FW_AIRSPD_MAX 30 and
# TRIM 20 m/s (stock 20 / 15) fit the JSBSim relay_uav. FW_AIRSPD_STALL 7 m/s and
# COM_OBL_RC_ACT 0 (Position mode) are stock, as relay-companion preflight reads them.
DEFAULT_PARAMS = {
    "COM_OF_LOSS_T": 1.0, "COM_OBL_RC_ACT": 0.0, "NAV_LOITER_RAD": 80.0,
    "FW_AIRSPD_MIN": 10.0, "FW_AIRSPD_MAX": 30.0, "FW_AIRSPD_TRIM": 20.0,
    "FW_AIRSPD_STALL": 7.0, "FW_R_LIM": 50.0,
    "FW_P_LIM_MAX": 30.0, "FW_P_LIM_MIN": -30.0, "FW_T_CLMB_MAX": 5.0, "FW_T_SINK_MAX": 5.0,
    "RTL_RETURN_ALT": 60.0, "MIS_TAKEOFF_ALT": 50.0, "MAV_SYS_ID": 1.0,
}

# setpoint type_mask bits (POSITION_TARGET_TYPEMASK)
_POS_IGNORE = 0b111
_VEL_IGNORE = 0b111000


@dataclass(slots=True)
class Setpoint:
    kind: str  # "attitude", "rates", "position", "position_velocity", "velocity"
    roll_rad: float = 0.0
    pitch_rad: float = 0.0
    thrust: float | None = None
    rates: tuple[float, float, float] = (0.0, 0.0, 0.0)
    north_m: float = 0.0
    east_m: float = 0.0
    alt_amsl_m: float | None = None
    course_rad: float = 0.0


def command_alt_amsl(v: Vehicle, c: Cmd) -> float:
    """A DO_ORBIT/DO_REPOSITION altitude: AMSL in the global frames, above home in the
    relative ones (COMMAND_LONG is relative); not finite (or not above ground) keeps the
    current altitude."""
    if c.frame in (mav.MAV_FRAME_GLOBAL, mav.MAV_FRAME_GLOBAL_INT):
        if math.isfinite(c.z) and c.z > v.home_alt_amsl_m:
            return float(c.z)
    elif math.isfinite(c.z) and c.z > 0:
        return v.home_alt_amsl_m + float(c.z)
    return v.state().alt_amsl_m


class Px4:
    name = "px4"
    VERSION = (1, 15, 0)
    INT_PARAMS = frozenset({"COM_OBL_RC_ACT", "MAV_SYS_ID"})

    def __init__(self) -> None:
        self.sp: Setpoint | None = None
        self.att_roll = 0.0
        self.att_pitch = 0.0
        self._air_start = False

    def default_params(self) -> dict[str, float]:
        return dict(DEFAULT_PARAMS)

    def initial_mode(self) -> int:
        return px4_mode(MANUAL)

    def air_start_mode(self, v: Vehicle) -> int:
        self._air_start = True  # the first step puts the loiter circle through the start
        return AUTO_LOITER

    def _air_start_loiter(self, v: Vehicle, st: FdmState) -> None:
        """An air start (a test convenience, not a PX4 feature) flies on in Hold along a
        NAV_LOITER_RAD circle (clockwise, PX4's default) through the start point and tangent
        to the start heading, instead of banking hard onto a circle centred on itself."""
        self._air_start = False
        if v.mode != AUTO_LOITER or v.loiter is None:
            return
        n, e = v.ne_of(st)
        r = abs(v.params["NAV_LOITER_RAD"])
        right = st.yaw_rad + math.pi / 2.0  # clockwise: the centre is off the right wing
        v.loiter = LoiterTarget(n + r * math.cos(right), e + r * math.sin(right),
                                v.loiter.alt_amsl_m, r)

    def mode_name(self, mode: int) -> str:
        main, sub = (mode >> 16) & 0xFF, (mode >> 24) & 0xFF
        name = _MAIN_NAMES.get(main, f"MAIN{main}")
        return f"{name}.{_SUB_NAMES.get(sub, sub)}" if main == AUTO else name

    def heartbeat(self, v: Vehicle) -> tuple[int, int, int, int, int]:
        base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if v.armed:
            base |= mav.MAV_MODE_FLAG_SAFETY_ARMED
        main = (v.mode >> 16) & 0xFF
        if main != MANUAL:
            base |= mav.MAV_MODE_FLAG_STABILIZE_ENABLED
        if main in (AUTO, OFFBOARD, POSCTL):
            base |= mav.MAV_MODE_FLAG_GUIDED_ENABLED
        if main in (AUTO, OFFBOARD):
            base |= mav.MAV_MODE_FLAG_AUTO_ENABLED
        if main in (MANUAL, STABILIZED, ACRO, ALTCTL, POSCTL):
            base |= mav.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        status = mav.MAV_STATE_ACTIVE if v.armed else mav.MAV_STATE_STANDBY
        if not v.booted():
            status = mav.MAV_STATE_BOOT if v.t_s < 1.0 else mav.MAV_STATE_UNINIT
        return mav.MAV_TYPE_FIXED_WING, mav.MAV_AUTOPILOT_PX4, base, v.mode, status

    def ready_to_launch(self, v: Vehicle) -> bool:
        return v.mode == AUTO_TAKEOFF

    def taking_off(self, v: Vehicle) -> bool:
        return v.flying and v.mode == AUTO_TAKEOFF

    def offboard_signal(self, v: Vehicle) -> bool:
        return v.t_s - v.last_setpoint_s <= v.params["COM_OF_LOSS_T"]

    def on_mode_change(self, v: Vehicle, old: int, new: int) -> None:
        st = v.state()
        if new == AUTO_LOITER or (new >> 16) & 0xFF in (POSCTL, ALTCTL):
            v.loiter = v.loiter_here(st)
        elif new == AUTO_RTL:
            v.loiter = LoiterTarget(0.0, 0.0, v.home_alt_amsl_m + v.params["RTL_RETURN_ALT"],
                                    v.params["NAV_LOITER_RAD"])
        elif new == AUTO_TAKEOFF:
            v.loiter = None
            v.takeoff_alt_m = v.params["MIS_TAKEOFF_ALT"]
            v.launch_heading_rad = st.yaw_rad
        elif new == MODE_OFFBOARD:
            self.att_roll, self.att_pitch = st.roll_rad, st.pitch_rad
            v.loiter = v.loiter_here(st)

    def try_mode(self, v: Vehicle, mode: int) -> int:
        """Commander's DO_SET_MODE: an unknown main mode changes nothing (ACCEPTED), an
        unknown AUTO sub-mode or a mode whose requirements fail is TEMPORARILY_REJECTED."""
        main, sub = (mode >> 16) & 0xFF, (mode >> 24) & 0xFF
        if main not in _MAIN_NAMES:
            return ACCEPTED  # desired state MAX: TRANSITION_NOT_CHANGED
        if main == AUTO and sub == 0:
            sub, mode = SUB_MISSION, px4_mode(AUTO, SUB_MISSION)
        if main == AUTO and sub not in _SUB_NAMES:
            v.statustext(mav.MAV_SEVERITY_CRITICAL, "Unsupported auto mode")
            return TEMP_REJECTED
        if main == AUTO and sub in (SUB_READY, SUB_MISSION, SUB_LAND):
            return TEMP_REJECTED  # no mission / landing emulated: requirements not met
        if main == OFFBOARD and not self.offboard_signal(v):
            v.statustext(mav.MAV_SEVERITY_CRITICAL,
                         "Switching to Offboard is currently not available")
            return TEMP_REJECTED
        if mode != v.mode:
            v.set_mode(mode)
        return ACCEPTED

    def base_mode_only(self, v: Vehicle, base: int) -> int:
        """DO_SET_MODE without the custom-mode flag: PX4 maps the base-mode flags."""
        if base & mav.MAV_MODE_FLAG_AUTO_ENABLED:
            return self.try_mode(v, px4_mode(AUTO, SUB_MISSION))
        if base & mav.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED:
            if base & mav.MAV_MODE_FLAG_GUIDED_ENABLED:
                return self.try_mode(v, px4_mode(POSCTL))
            if base & mav.MAV_MODE_FLAG_STABILIZE_ENABLED:
                return self.try_mode(v, px4_mode(STABILIZED))
            return self.try_mode(v, px4_mode(MANUAL))
        return ACCEPTED

    # --- incoming -------------------------------------------------------------------------------
    def handle(self, v: Vehicle, msg: Any) -> None:
        kind = msg.get_type()
        if kind in ("COMMAND_LONG", "COMMAND_INT"):
            c = cmd_from(msg)
            assert c is not None
            v.ack(c.command, self.command(v, c))
        elif kind == "SET_MODE":
            if msg.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                v.ack(mav.MAVLINK_MSG_ID_SET_MODE, self.try_mode(v, int(msg.custom_mode)))
        elif kind == "SET_ATTITUDE_TARGET":
            self.attitude_setpoint(v, msg)
        elif kind in ("SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT"):
            self.position_setpoint(v, msg, kind == "SET_POSITION_TARGET_GLOBAL_INT")

    def command(self, v: Vehicle, c: Cmd) -> int:
        cmd = c.command
        if cmd == mav.MAV_CMD_DO_SET_MODE:
            base = ip(c.p1, 0) & 0xFF
            if not base & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return self.base_mode_only(v, base)
            return self.try_mode(v, px4_mode(ip(c.p2, 0) & 0xFF, ip(c.p3, 0) & 0xFF))
        if cmd == mav.MAV_CMD_MISSION_START:
            v.statustext(mav.MAV_SEVERITY_CRITICAL, "Mission start denied! No valid mission")
            return DENIED
        if cmd == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            force = ip(round(c.p2) if math.isfinite(c.p2) else c.p2) == 21196
            if c.p1 == 1.0:
                if not v.armed and not v.booted() and not force:
                    v.statustext(mav.MAV_SEVERITY_CRITICAL, "Arming denied: system not ready")
                    return TEMP_REJECTED
                v.armed = True
                return ACCEPTED
            if c.p1 == 0.0:
                if v.armed and v.flying and not force:
                    v.statustext(mav.MAV_SEVERITY_CRITICAL, "Disarming denied: not landed")
                    return TEMP_REJECTED
                v.armed = False
                return ACCEPTED
            return DENIED
        if cmd == mav.MAV_CMD_NAV_TAKEOFF:
            if math.isfinite(c.z) and c.z > v.home_alt_amsl_m:
                v.params["MIS_TAKEOFF_ALT"] = float(c.z - v.home_alt_amsl_m)  # param7 is AMSL
            if v.flying:
                return TEMP_REJECTED
            return self.try_mode(v, AUTO_TAKEOFF)
        if cmd == mav.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            res = self.try_mode(v, AUTO_RTL)
            if res == ACCEPTED:
                v.statustext(mav.MAV_SEVERITY_INFO, "Returning to launch")
            return res
        if cmd == mav.MAV_CMD_DO_ORBIT:
            # fixed wing: an orbit is a loiter (radius param1, negative = counter-clockwise)
            lat, lon = (c.x * 1e-7, c.y * 1e-7) if c.is_int else (c.x, c.y)
            if not (math.isfinite(lat) and math.isfinite(lon)) or not (-90 <= lat <= 90):
                st = v.state()
                lat, lon = st.lat_deg, st.lon_deg
            if v.mode != AUTO_LOITER:
                v.set_mode(AUTO_LOITER)
            n, e = v.ne_of_latlon(lat, lon)
            r = abs(c.p1) if math.isfinite(c.p1) and c.p1 != 0 else v.params["NAV_LOITER_RAD"]
            v.loiter = LoiterTarget(n, e, command_alt_amsl(v, c), r,
                                    ccw=math.isfinite(c.p1) and c.p1 < 0)
            return ACCEPTED
        if cmd == mav.MAV_CMD_NAV_LOITER_UNLIM:
            return self.try_mode(v, AUTO_LOITER)
        if cmd == mav.MAV_CMD_DO_CHANGE_SPEED:
            if not (v.params["FW_AIRSPD_MIN"] <= c.p2 <= v.params["FW_AIRSPD_MAX"]):
                return DENIED
            v.params["FW_AIRSPD_TRIM"] = float(c.p2)
            return ACCEPTED
        if cmd == mav.MAV_CMD_DO_REPOSITION:
            lat, lon = (c.x * 1e-7, c.y * 1e-7) if c.is_int else (c.x, c.y)
            if not (math.isfinite(lat) and math.isfinite(lon)) or not (-90 <= lat <= 90):
                return DENIED
            alt = command_alt_amsl(v, c)
            if v.mode != AUTO_LOITER:
                v.set_mode(AUTO_LOITER)
            n, e = v.ne_of_latlon(lat, lon)
            # stock PX4 takes neither radius (param3) nor direction (param4 is a yaw) from
            # DO_REPOSITION: Hold at NAV_LOITER_RAD, clockwise (navigator_main.cpp)
            v.loiter = LoiterTarget(n, e, alt, abs(v.params["NAV_LOITER_RAD"]))
            return ACCEPTED
        return UNSUPPORTED

    def attitude_setpoint(self, v: Vehicle, msg: Any) -> None:
        mask = int(msg.type_mask)
        thrust = float(msg.thrust) if not mask & 0b01000000 and math.isfinite(msg.thrust) else None
        if not mask & 0b10000000:
            try:
                roll, pitch, _ = euler_from_quaternion(msg.q)
            except ValueError:
                return  # invalid setpoint: not counted as offboard signal
            self.sp = Setpoint("attitude", roll, pitch, thrust)
        elif (mask & 0b111) != 0b111:
            rates = tuple(float(x) if math.isfinite(x) else 0.0 for x in (
                msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate))
            self.sp = Setpoint("rates", thrust=thrust, rates=rates)  # type: ignore[arg-type]
        else:
            return
        v.last_setpoint_s = v.t_s

    def position_setpoint(self, v: Vehicle, msg: Any, is_global: bool) -> None:
        mask = int(msg.type_mask)
        has_pos = (mask & _POS_IGNORE) != _POS_IGNORE
        has_vel = (mask & _VEL_IGNORE) != _VEL_IGNORE
        if not has_pos and not has_vel:
            return
        v.last_setpoint_s = v.t_s
        if not has_pos:
            self.sp = Setpoint("velocity") if self.sp is None else self.sp
            return  # velocity-only: keeps OFFBOARD alive, ignored by fixed-wing PX4
        if is_global:
            n, e = v.ne_of_latlon(msg.lat_int * 1e-7, msg.lon_int * 1e-7)
            rel = msg.coordinate_frame in (mav.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                                           mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
            alt = v.home_alt_amsl_m + msg.alt if rel else msg.alt
        else:
            n, e, alt = msg.x, msg.y, v.home_alt_amsl_m - msg.z
        if not all(math.isfinite(x) for x in (n, e, alt)):
            return
        course = math.atan2(msg.vy, msg.vx) if has_vel and math.hypot(msg.vx, msg.vy) > 0.5 else 0.0
        kind = "position_velocity" if has_vel and math.hypot(msg.vx, msg.vy) > 0.5 else "position"
        self.sp = Setpoint(kind, north_m=float(n), east_m=float(e), alt_amsl_m=float(alt),
                           course_rad=course)

    # --- flying ----------------------------------------------------------------------------------
    def demand(self, v: Vehicle, st: FdmState, dt: float) -> Demand:
        if self._air_start:
            self._air_start_loiter(v, st)
        trim = clamp_airspeed(v, v.params["FW_AIRSPD_TRIM"])
        mode = v.mode
        if mode == MODE_OFFBOARD and not self.offboard_signal(v):
            v.set_mode(AUTO_RTL)  # offboard loss failsafe, silently (as on the API link)
            mode = v.mode
        if mode == AUTO_TAKEOFF:
            rel = st.alt_amsl_m - v.home_alt_amsl_m
            if rel < v.takeoff_alt_m - 2.0:
                return v.takeoff_demand(st)
            v.set_mode(AUTO_LOITER)
            assert v.loiter is not None
            v.loiter.alt_amsl_m = v.home_alt_amsl_m + v.takeoff_alt_m
            mode = v.mode
        if mode == MODE_OFFBOARD:
            return self.offboard_demand(v, st, dt, trim)
        if v.loiter is None:
            v.loiter = v.loiter_here(st)
        if (mode >> 16) & 0xFF in (AUTO, POSCTL, ALTCTL):
            return v.loiter_demand(st, v.loiter, trim)
        # MANUAL / STABILIZED / ACRO with no RC: centred sticks, throttle low
        return Demand(bank_rad=0.0, airspeed_m_s=trim, pitch_rad=0.0, throttle=0.0)

    def offboard_demand(self, v: Vehicle, st: FdmState, dt: float, trim: float) -> Demand:
        sp = self.sp
        if sp is None or sp.kind == "velocity":
            assert v.loiter is not None
            return Demand(bank_rad=0.0, airspeed_m_s=trim, alt_amsl_m=v.loiter.alt_amsl_m)
        if sp.kind == "attitude":
            d = Demand(bank_rad=sp.roll_rad, airspeed_m_s=trim, pitch_rad=sp.pitch_rad)
            d.throttle = sp.thrust
            return d
        if sp.kind == "rates":
            lim = v.loops.limits
            self.att_roll = clip(self.att_roll + sp.rates[0] * dt, -lim.roll_max_rad,
                                 lim.roll_max_rad)
            self.att_pitch = clip(self.att_pitch + sp.rates[1] * dt, lim.pitch_min_rad,
                                  lim.pitch_max_rad)
            d = Demand(bank_rad=self.att_roll, airspeed_m_s=trim, pitch_rad=self.att_pitch)
            d.throttle = sp.thrust
            return d
        n, e = v.ne_of(st)
        if sp.kind == "position_velocity":
            # follow the line through the point along the velocity's course
            dn, de = n - sp.north_m, e - sp.east_m
            cross = -dn * math.sin(sp.course_rad) + de * math.cos(sp.course_rad)
            desired = sp.course_rad - math.atan(cross / 40.0)
            bank = v.course_bank(st, wrap_pi(desired), v.bank_limit())
            return Demand(bank_rad=bank, airspeed_m_s=trim, alt_amsl_m=sp.alt_amsl_m)
        tgt = LoiterTarget(sp.north_m, sp.east_m, sp.alt_amsl_m or st.alt_amsl_m,
                           v.params["NAV_LOITER_RAD"])
        return v.loiter_demand(st, tgt, trim)
