"""ArduPlane personality: custom modes, arming, TAKEOFF, and the GUIDED subset a companion
uses (GUIDED_CHANGE_SPEED/ALTITUDE/HEADING, SET_ATTITUDE_TARGET, DO_REPOSITION,
SET_POSITION_TARGET_GLOBAL_INT), with the ACK results and refusals measured on real
ArduPlane SITL (see docs/sitl-testing.md and shared design "Autopilot adapters").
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

MANUAL, CIRCLE, STABILIZE, FBWA, FBWB, AUTO, RTL, LOITER, TAKEOFF, GUIDED = (
    0, 1, 2, 5, 6, 10, 11, 12, 13, 15)
MODE_NAMES = {MANUAL: "MANUAL", CIRCLE: "CIRCLE", STABILIZE: "STABILIZE", FBWA: "FBWA",
              FBWB: "FBWB", AUTO: "AUTO", RTL: "RTL", LOITER: "LOITER", TAKEOFF: "TAKEOFF",
              GUIDED: "GUIDED"}
FORCE_MAGIC = 21196
ACCEPTED: int = int(mav.MAV_RESULT_ACCEPTED)
TEMP_REJECTED: int = int(mav.MAV_RESULT_TEMPORARILY_REJECTED)
DENIED: int = int(mav.MAV_RESULT_DENIED)
UNSUPPORTED: int = int(mav.MAV_RESULT_UNSUPPORTED)
FAILED: int = int(mav.MAV_RESULT_FAILED)

DEFAULT_PARAMS = {
    "GUIDED_TIMEOUT": 3.0, "AIRSPEED_MIN": 10.0, "AIRSPEED_MAX": 30.0, "AIRSPEED_CRUISE": 20.0,
    "ROLL_LIMIT_DEG": 45.0, "PTCH_LIM_MAX_DEG": 20.0, "PTCH_LIM_MIN_DEG": -25.0,
    "TECS_CLMB_MAX": 5.0, "TECS_SINK_MAX": 5.0, "TKOFF_ALT": 50.0, "WP_LOITER_RAD": 60.0,
    "RTL_ALTITUDE": 100.0, "NAVL1_PERIOD": 17.0, "NAVL1_DAMPING": 0.75, "FS_GCS_ENABL": 0.0, "ARMING_CHECK": 1.0, "SYSID_THISMAV": 1.0,
    # TECS' height-demand filter time constant (s), as AP_TECS::_update_height_demand (see
    # demand()); real ArduPlane's default, 3 s. 0 = off (the emulator's own height loop only,
    # 0.6/s on the height error: faster than ArduPlane for small, often re-sent targets)
    "TECS_HDEM_TCONST": 3.0,
}


@dataclass(slots=True)
class GuidedState:
    """ArduPlane's guided_state: every field is cleared on a mode change."""

    airspeed_target: float | None = None
    airspeed_accel: float = 1000.0
    airspeed_cmd: float | None = None
    alt_target: float | None = None  # AMSL
    alt_rate: float = 0.0  # 0 = as fast as TECS allows
    alt_cmd: float | None = None
    heading_target: float | None = None  # rad, clockwise from north
    heading_is_cog: bool = True
    heading_accel: float = 0.05
    roll_cd_t: float = -1e9
    roll_rad: float = 0.0
    pitch_t: float = -1e9
    pitch_rad: float = 0.0
    yaw_t: float = -1e9
    yaw_rad: float = 0.0
    throttle_t: float = -1e9
    throttle: float = 0.0


class ArduPlane:
    name = "ardupilot"
    LOITER_LAW = "l1"  # ArduPilot's AP_L1_Control loiter

    def __init__(self) -> None:
        self.g = GuidedState()
        self._hdem: list[float] | None = None  # TECS height demand: last input, rate-limited, filtered

    # --- identity ----------------------------------------------------------------------------
    def default_params(self) -> dict[str, float]:
        return dict(DEFAULT_PARAMS)

    def initial_mode(self) -> int:
        return MANUAL

    def air_start_mode(self, v: Vehicle) -> int:
        return GUIDED

    def mode_name(self, mode: int) -> str:
        return MODE_NAMES.get(mode, f"MODE{mode}")

    def heartbeat(self, v: Vehicle) -> tuple[int, int, int, int, int]:
        # as GCS_MAVLINK_Plane::base_mode(): no AUTO flag in any mode; stick mixing (on by
        # default) adds MANUAL_INPUT everywhere
        base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mav.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        if v.mode != MANUAL:
            base |= mav.MAV_MODE_FLAG_STABILIZE_ENABLED
        if v.mode in (GUIDED, AUTO, RTL, LOITER, TAKEOFF, CIRCLE):
            base |= mav.MAV_MODE_FLAG_GUIDED_ENABLED
        if v.armed:
            base |= mav.MAV_MODE_FLAG_SAFETY_ARMED
        if v.flying:
            status = mav.MAV_STATE_ACTIVE
        elif v.t_s < 1.0:
            status = mav.MAV_STATE_CALIBRATING  # INITIALISING
        else:
            status = mav.MAV_STATE_STANDBY
        return mav.MAV_TYPE_FIXED_WING, mav.MAV_AUTOPILOT_ARDUPILOTMEGA, base, v.mode, status

    def ready_to_launch(self, v: Vehicle) -> bool:
        return v.mode in (TAKEOFF, AUTO)

    def taking_off(self, v: Vehicle) -> bool:
        return v.flying and v.mode in (TAKEOFF, AUTO) and v.loiter is None

    def on_mode_change(self, v: Vehicle, old: int, new: int) -> None:
        self.g = GuidedState()  # targets reset on every mode change
        self._hdem = None
        st = v.state()
        if new in (GUIDED, LOITER, AUTO, CIRCLE):
            v.loiter = v.loiter_here(st)
        elif new == RTL:
            v.loiter = LoiterTarget(0.0, 0.0, v.home_alt_amsl_m + v.params["RTL_ALTITUDE"],
                                    v.params["WP_LOITER_RAD"])
        elif new == TAKEOFF:
            v.loiter = None
            v.takeoff_alt_m = v.params["TKOFF_ALT"]
            v.launch_heading_rad = st.yaw_rad

    def set_mode_checked(self, v: Vehicle, mode: int) -> int:
        if mode not in MODE_NAMES:
            return FAILED
        if mode != v.mode:
            v.set_mode(mode)
        # else nothing: Plane::set_mode (ArduPlane/system.cpp) returns true at once when
        # already in the mode ("don't switch modes if we are already in the correct mode"),
        # so asking for GUIDED in GUIDED keeps every guided target and override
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
                res = self.set_mode_checked(v, int(msg.custom_mode))
            else:
                res = UNSUPPORTED
            v.ack(mav.MAVLINK_MSG_ID_SET_MODE, res)
        elif kind == "SET_ATTITUDE_TARGET":
            self.attitude_target(v, msg)
        elif kind == "SET_POSITION_TARGET_GLOBAL_INT":
            self.position_target(v, msg)
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            self.position_target_local(v, msg)

    def command(self, v: Vehicle, c: Cmd) -> int:
        cmd = c.command
        if cmd == mav.MAV_CMD_DO_SET_MODE:
            if ip(c.p1, 0) & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return self.set_mode_checked(v, ip(c.p2))
            return UNSUPPORTED
        if cmd == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            return self.arm_disarm(v, c)
        if cmd == mav.MAV_CMD_NAV_TAKEOFF:
            # ArduPlane takes NAV_TAKEOFF only for a QuadPlane: a fixed wing says FAILED
            # (use TAKEOFF mode and TKOFF_ALT instead)
            return FAILED
        if cmd == mav.MAV_CMD_MISSION_START:
            if (math.isfinite(c.p1) and c.p1 != 0) or (math.isfinite(c.p2) and c.p2 != 0):
                return DENIED
            return self.set_mode_checked(v, AUTO)
        if cmd == mav.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return self.set_mode_checked(v, RTL)
        if cmd == mav.MAV_CMD_NAV_LOITER_UNLIM:
            return self.set_mode_checked(v, LOITER)
        if cmd == mav.MAV_CMD_DO_CHANGE_SPEED:
            # ignored (FAILED) in failsafe or pilot modes: only GUIDED and AUTO take it
            if v.mode not in (GUIDED, AUTO):
                return FAILED
            if ip(c.p1) not in (0, 1) or not (v.params["AIRSPEED_MIN"] <= c.p2
                                               <= v.params["AIRSPEED_MAX"]):
                return FAILED
            if ip(c.p1) == 0:
                v.params["AIRSPEED_CRUISE"] = float(c.p2)
            return ACCEPTED
        if cmd == mav.MAV_CMD_DO_CHANGE_ALTITUDE:
            # param1 altitude, param2 frame: moves the current target point's altitude
            frame = ip(c.p2)
            if frame in (mav.MAV_FRAME_GLOBAL_RELATIVE_ALT, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
                base = v.home_alt_amsl_m
            elif frame in (mav.MAV_FRAME_GLOBAL, mav.MAV_FRAME_GLOBAL_INT):
                base = 0.0
            else:
                return DENIED
            if not math.isfinite(c.p1):
                return DENIED
            if v.loiter is not None:
                v.loiter.alt_amsl_m = base + float(c.p1)
            return ACCEPTED
        if cmd == mav.MAV_CMD_GUIDED_CHANGE_SPEED:
            return self.change_speed(v, c)
        if cmd == mav.MAV_CMD_GUIDED_CHANGE_ALTITUDE:
            return self.change_altitude(v, c)
        if cmd == mav.MAV_CMD_GUIDED_CHANGE_HEADING:
            return self.change_heading(v, c)
        if cmd == mav.MAV_CMD_DO_REPOSITION:
            return self.reposition(v, c)
        return UNSUPPORTED

    def arm_disarm(self, v: Vehicle, c: Cmd) -> int:
        force = ip(round(c.p2) if math.isfinite(c.p2) else c.p2) == FORCE_MAGIC
        if c.p1 == 1.0:
            if v.armed:
                return ACCEPTED
            if not v.booted() and not force:
                v.statustext(mav.MAV_SEVERITY_CRITICAL, "PreArm: AHRS: waiting for home")
                return FAILED
            v.armed = True
            v.statustext(mav.MAV_SEVERITY_INFO, "Arming motors")
            return ACCEPTED
        if c.p1 == 0.0:
            if not v.armed:
                return ACCEPTED
            if v.flying and not force:
                v.statustext(mav.MAV_SEVERITY_CRITICAL, "Disarm: not while flying")
                return FAILED
            v.armed = False
            v.statustext(mav.MAV_SEVERITY_INFO, "Disarming motors")
            return ACCEPTED
        return DENIED

    def change_speed(self, v: Vehicle, c: Cmd) -> int:
        if v.mode != GUIDED:
            return FAILED
        if ip(c.p1) != mav.SPEED_TYPE_AIRSPEED:
            return DENIED
        if not (math.isfinite(c.p2) and v.params["AIRSPEED_MIN"] <= c.p2
                <= v.params["AIRSPEED_MAX"]):
            return FAILED
        self.g.airspeed_target = float(c.p2)
        self.g.airspeed_accel = 1000.0 if c.p3 == 0 or not math.isfinite(c.p3) else abs(c.p3)
        if self.g.airspeed_cmd is None:
            self.g.airspeed_cmd = v.state().airspeed_m_s
        return ACCEPTED

    def change_altitude(self, v: Vehicle, c: Cmd) -> int:
        if v.mode != GUIDED:
            return FAILED
        if not math.isfinite(c.z) or c.z == 0.0 or c.z == -1.0:
            return DENIED
        if c.frame in (mav.MAV_FRAME_GLOBAL_RELATIVE_ALT, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
            target = v.home_alt_amsl_m + c.z
        elif c.frame in (mav.MAV_FRAME_GLOBAL, mav.MAV_FRAME_GLOBAL_INT):
            target = c.z
        else:
            return DENIED
        self.g.alt_target = float(target)
        self.g.alt_rate = 0.0 if c.p3 == 0 or not math.isfinite(c.p3) else abs(c.p3)
        self.g.alt_cmd = v.state().alt_amsl_m
        return ACCEPTED

    def change_heading(self, v: Vehicle, c: Cmd) -> int:
        if v.mode != GUIDED:
            return FAILED
        if not (math.isfinite(c.p2) and 0.0 <= c.p2 < 360.0):
            return DENIED
        kind = ip(c.p1)
        if kind == mav.HEADING_TYPE_DEFAULT:
            self.g.heading_target = None
            return ACCEPTED
        if kind not in (mav.HEADING_TYPE_COURSE_OVER_GROUND, mav.HEADING_TYPE_HEADING):
            return DENIED
        self.g.heading_target = wrap_pi(math.radians(c.p2))
        self.g.heading_is_cog = kind == mav.HEADING_TYPE_COURSE_OVER_GROUND
        self.g.heading_accel = max(c.p3, 0.05) if math.isfinite(c.p3) else 0.05
        return ACCEPTED

    def reposition(self, v: Vehicle, c: Cmd) -> int:
        if not c.is_int:
            return UNSUPPORTED
        lat, lon = c.x * 1e-7, c.y * 1e-7
        if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0) or (c.x == 0 and c.y == 0):
            return DENIED
        if not (ip(c.p2, 0) & mav.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE) and v.mode != GUIDED:
            return FAILED
        st = v.state()
        if math.isfinite(c.z):
            if c.frame in (mav.MAV_FRAME_GLOBAL_RELATIVE_ALT, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
                alt = v.home_alt_amsl_m + c.z
            elif c.frame in (mav.MAV_FRAME_GLOBAL, mav.MAV_FRAME_GLOBAL_INT):
                alt = c.z
            else:
                return DENIED
        else:
            alt = st.alt_amsl_m
        # GCS_MAVLINK_Plane::handle_command_int_do_reposition calls plane.set_mode(GUIDED),
        # and Plane::set_mode (ArduPlane/system.cpp) returns at once when already in GUIDED:
        # Mode::enter() is not run, so guided_state (the roll/pitch/throttle overrides, the
        # CHANGE_SPEED and CHANGE_ALTITUDE targets) survives. Only from another mode
        # (param2 bit 0) is GUIDED entered and every target reset.
        was_guided = v.mode == GUIDED
        if not was_guided:
            v.set_mode(GUIDED)
        # ...it then cancels a CHANGE_HEADING target (target_heading_type = GUIDED_HEADING_NONE)
        self.g.heading_target = None
        n, e = v.ne_of_latlon(lat, lon)
        # set_guided_WP: loiter.direction = -1 (CCW) if WP_LOITER_RAD < 0 or loiter_ccw, and
        # loiter_ccw = param4 not NaN and not 0; set_radius_and_direction only if param3 > 0,
        # else ModeGuided's active radius stays (WP_LOITER_RAD after entering GUIDED)
        ccw = (math.isfinite(c.p4) and c.p4 != 0) or v.params["WP_LOITER_RAD"] < 0
        radius = abs(v.params["WP_LOITER_RAD"])
        if math.isfinite(c.p3) and c.p3 > 0:
            radius = float(c.p3)
        elif was_guided and v.loiter is not None:
            radius = v.loiter.radius_m
        v.loiter = LoiterTarget(n, e, alt, radius, ccw=ccw)
        return ACCEPTED

    def attitude_target(self, v: Vehicle, msg: Any) -> None:
        if v.mode != GUIDED:
            return  # ignored outside GUIDED (no ACK either way)
        try:
            roll, pitch, yaw = euler_from_quaternion(msg.q)
        except ValueError:
            v.statustext(mav.MAV_SEVERITY_WARNING, "SET_ATTITUDE_TARGET: bad quaternion")
            return
        use = (msg.type_mask ^ 0xFF) & 0xFF
        att = use & 0b10000111
        t = v.t_s
        if att & 0b10000001 or att == 0b10000000:
            self.g.roll_rad, self.g.roll_cd_t = roll, t
        if att & 0b10000010 or att == 0b10000000:
            self.g.pitch_rad, self.g.pitch_t = pitch, t
        if att & 0b10000100 or att == 0b10000000:
            self.g.yaw_rad, self.g.yaw_t = yaw, t
        if use & 0b01000000 and math.isfinite(msg.thrust):
            self.g.throttle, self.g.throttle_t = clip(msg.thrust, 0.0, 1.0), t

    def position_target(self, v: Vehicle, msg: Any) -> None:
        if v.mode != GUIDED:
            return
        if msg.coordinate_frame in (mav.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                                    mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
            base = v.home_alt_amsl_m
        elif msg.coordinate_frame in (mav.MAV_FRAME_GLOBAL, mav.MAV_FRAME_GLOBAL_INT):
            base = 0.0
        else:
            v.statustext(mav.MAV_SEVERITY_WARNING,
                         "Invalid coord frame in SET_POSTION_TARGET_GLOBAL_INT")
            return
        if msg.type_mask & mav.POSITION_TARGET_TYPEMASK_Z_IGNORE or not math.isfinite(msg.alt):
            return
        # lat/lon are ignored: the altitude becomes the target of the guided loiter point
        assert v.loiter is not None
        v.loiter.alt_amsl_m = base + float(msg.alt)

    def position_target_local(self, v: Vehicle, msg: Any) -> None:
        """SET_POSITION_TARGET_LOCAL_NED: GUIDED and MAV_FRAME_LOCAL_OFFSET_NED only; the
        altitude moves by -z, nothing else is used."""
        if v.mode != GUIDED or msg.coordinate_frame != mav.MAV_FRAME_LOCAL_OFFSET_NED:
            return
        if not math.isfinite(msg.z) or v.loiter is None:
            return
        v.loiter.alt_amsl_m -= float(msg.z)
        v.statustext(mav.MAV_SEVERITY_INFO,
                     f"Change alt to {v.loiter.alt_amsl_m - v.home_alt_amsl_m:.1f}")

    # --- flying ------------------------------------------------------------------------------
    def demand(self, v: Vehicle, st: FdmState, dt: float) -> Demand:
        d = self._mode_demand(v, st, dt)
        tconst = v.params.get("TECS_HDEM_TCONST", 0.0)
        if tconst > 0.0 and d.alt_amsl_m is not None and d.climb_m_s is None \
                and d.pitch_rad is None:
            d.climb_m_s = self._height_demand(v, st, d.alt_amsl_m, tconst, dt)
        else:
            self._hdem = None
        return d

    def _height_demand(self, v: Vehicle, st: FdmState, target_m: float, tconst: float,
                       dt: float) -> float:
        """AP_TECS::_update_height_demand: 2-point average of the demanded height, rate
        limited to TECS_CLMB_MAX / TECS_SINK_MAX, then a first-order lag of ``tconst`` whose
        rate is fed forward; the emulator's height gain (0.6/s) closes on the lagged demand.
        Returns the climb-rate demand (the inner TECS clips it to its limits)."""
        if self._hdem is None:
            self._hdem = [target_m, st.alt_amsl_m, st.alt_amsl_m]  # starts from where it is
        prev_in, ltd, lpf = self._hdem
        hgt = 0.5 * (target_m + prev_in)
        lim = v.loops.limits
        ltd += clip(hgt - ltd, -lim.sink_max_m_s * dt, lim.climb_max_m_s * dt)
        coef = min(dt / (dt + max(tconst, dt)), 1.0)
        rate_ff = (ltd - lpf) / tconst
        lpf = ltd * coef + (1.0 - coef) * lpf
        self._hdem = [target_m, ltd, lpf]
        return rate_ff + 0.6 * (lpf - st.alt_amsl_m)

    def _mode_demand(self, v: Vehicle, st: FdmState, dt: float) -> Demand:
        cruise = clamp_airspeed(v, v.params["AIRSPEED_CRUISE"])
        mode = v.mode
        if mode == TAKEOFF or (mode == AUTO and v.loiter is None):
            rel = st.alt_amsl_m - v.home_alt_amsl_m
            if v.loiter is None and rel < v.takeoff_alt_m - 2.0:
                return v.takeoff_demand(st)
            if v.loiter is None:
                v.loiter = v.loiter_here(st)
                v.loiter.alt_amsl_m = v.home_alt_amsl_m + v.takeoff_alt_m
                v.statustext(mav.MAV_SEVERITY_INFO, f"Takeoff complete at {rel:.2f}m")
            return v.loiter_demand(st, v.loiter, cruise)
        if mode in (LOITER, RTL, AUTO):
            assert v.loiter is not None
            return v.loiter_demand(st, v.loiter, cruise)
        if mode == CIRCLE:
            return Demand(bank_rad=math.radians(15.0), airspeed_m_s=cruise,
                          alt_amsl_m=v.loiter.alt_amsl_m if v.loiter else st.alt_amsl_m)
        if mode == GUIDED:
            return self.guided_demand(v, st, dt, cruise)
        # MANUAL / STABILIZE / FBWA / FBWB with no RC: sticks centred, throttle low
        return Demand(bank_rad=0.0, airspeed_m_s=cruise, pitch_rad=0.0, throttle=0.0)

    def guided_demand(self, v: Vehicle, st: FdmState, dt: float, cruise: float) -> Demand:
        g, t = self.g, v.t_s
        timeout = v.params["GUIDED_TIMEOUT"]
        if v.loiter is None:
            v.loiter = v.loiter_here(st)
        d = v.loiter_demand(st, v.loiter, cruise)
        # airspeed, slewed at the commanded acceleration
        if g.airspeed_target is not None:
            if g.airspeed_cmd is None:
                g.airspeed_cmd = st.airspeed_m_s
            step = g.airspeed_accel * dt
            g.airspeed_cmd += clip(g.airspeed_target - g.airspeed_cmd, -step, step)
            d.airspeed_m_s = clamp_airspeed(v, g.airspeed_cmd)
        # altitude: rate 0 -> straight to the target (TECS limits); else current + rate*dt
        if g.alt_target is not None:
            if g.alt_rate > 0.0:
                base = st.alt_amsl_m
                towards = 1.0 if g.alt_target > base else -1.0
                nxt = base + towards * g.alt_rate * dt
                g.alt_cmd = min(nxt, g.alt_target) if towards > 0 else max(nxt, g.alt_target)
                d.alt_amsl_m = g.alt_cmd
            else:
                d.alt_amsl_m = g.alt_target
        # heading hold (P on the error, bank limited by atan(a/g) and ROLL_LIMIT_DEG)
        if g.heading_target is not None:
            limit = math.atan(g.heading_accel / 9.80665)
            d.bank_rad = v.course_bank(st, g.heading_target, limit, use_heading=not g.heading_is_cog)
        if t - g.roll_cd_t < timeout:
            d.bank_rad = g.roll_rad
        if t - g.pitch_t < timeout:
            d.pitch_rad = g.pitch_rad
        if t - g.yaw_t < timeout:
            d.rudder = -clip(math.degrees(g.yaw_rad) / 45.0, -1.0, 1.0)
        if t - g.throttle_t < timeout:
            d.throttle = g.throttle
        return d
