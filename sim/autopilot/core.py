"""Shared vehicle logic of the autopilot emulator: one JSBSim aircraft, its inner loops, arming,
the flight modes every personality needs (loiter, heading hold, takeoff, return home), and
the queues through which a personality answers MAVLink.

A personality (``sim.autopilot.ardupilot``, ``sim.autopilot.px4``) decides which MAVLink
messages are accepted, what the heartbeat says and what each mode demands; this module does
the flying. Simulator time drives everything: ``Vehicle.step(t_s, dt_s)``.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Protocol

from companion.frames import GeoOrigin
from sim.autopilot.loops import (
    Demand,
    InnerLoops,
    Limits,
    clip,
    heading_bank,
    l1_loiter_bank,
    loiter_bank,
    wrap_pi,
)
from sim.fdm import Fdm, FdmState, Gust, Wind

# Delfshaven, Rotterdam (the default map's neighbourhood)
DEFAULT_HOME = (51.9075, 4.4455, 0.0)


class VehicleConfigError(ValueError):
    """A vehicle setting is not usable; the message names it."""


@dataclass(frozen=True, slots=True)
class VehicleConfig:
    """One emulated vehicle.

    ``instance`` I gives ArduPilot's port convention (UDP 14550+10I, TCP 5760+10I) and system
    id I+1; ``udp_port``/``tcp_port`` override the ports (0 = let the OS choose, None = the
    convention, -1 = do not open). ``boot_delay_s``: arming is refused this long after boot
    (real ArduPlane: 20-25 s while the EKF settles). ``start="air"`` starts flying, armed,
    at ``start_alt_m`` above home in the personality's loiter mode (for quick tests).
    """

    personality: str = "ardupilot"
    instance: int = 0
    sysid: int | None = None
    udp_port: int | None = None
    tcp_port: int | None = None
    home: tuple[float, float, float] = DEFAULT_HOME  # lat deg, lon deg, ground AMSL m
    boot_delay_s: float = 20.0
    start: str = "ground"
    start_alt_m: float = 100.0
    start_heading_deg: float = 0.0
    start_airspeed_m_s: float = 20.0
    start_offset_ne_m: tuple[float, float] = (0.0, 0.0)
    wind: Wind = field(default_factory=Wind)
    gusts: tuple[Gust, ...] = ()
    params: dict[str, float] = field(default_factory=dict)
    seed: int = 0  # JSBSim random seed (turbulence)
    boot_mode_reset_s: float = 0.0  # ArduPlane quirk: a mode set before this is replaced

    def __post_init__(self) -> None:
        if self.personality not in ("ardupilot", "px4"):
            raise VehicleConfigError(
                f"personality {self.personality!r} must be 'ardupilot' or 'px4'")
        if not (0 <= self.instance <= 200):
            raise VehicleConfigError(f"instance {self.instance!r} must be in 0..200")
        if self.sysid is not None and not (1 <= self.sysid <= 254):
            raise VehicleConfigError(f"system id {self.sysid!r} must be in 1..254")
        for name, port in (("udp_port", self.udp_port), ("tcp_port", self.tcp_port)):
            if port is not None and not (-1 <= port <= 65535):
                raise VehicleConfigError(f"{name} {port!r} must be -1, 0 or a port number")
        if self.start not in ("ground", "air"):
            raise VehicleConfigError(f"start {self.start!r} must be 'ground' or 'air'")
        if not (0.0 <= self.boot_mode_reset_s <= 600.0):
            raise VehicleConfigError(
                f"boot mode reset {self.boot_mode_reset_s!r} s must be in 0..600")
        if not (0.0 <= self.boot_delay_s <= 600.0):
            raise VehicleConfigError(f"boot delay {self.boot_delay_s!r} s must be in 0..600")
        if not (10.0 <= self.start_alt_m <= 2000.0):
            raise VehicleConfigError(f"start altitude {self.start_alt_m!r} m must be in 10..2000")
        if not (12.0 <= self.start_airspeed_m_s <= 30.0):
            raise VehicleConfigError(
                f"start airspeed {self.start_airspeed_m_s!r} m/s must be in 12..30")
        GeoOrigin(*self.home)  # validates

    @property
    def system_id(self) -> int:
        return self.sysid if self.sysid is not None else self.instance + 1

    def port_udp(self) -> int:
        return 14550 + 10 * self.instance if self.udp_port is None else self.udp_port

    def port_tcp(self) -> int:
        return 5760 + 10 * self.instance if self.tcp_port is None else self.tcp_port


@dataclass(slots=True)
class LoiterTarget:
    north_m: float
    east_m: float
    alt_amsl_m: float
    radius_m: float
    ccw: bool = False


class Personality(Protocol):
    name: str

    def default_params(self) -> dict[str, float]: ...

    def initial_mode(self) -> int: ...

    def air_start_mode(self, v: Vehicle) -> int: ...

    def mode_name(self, mode: int) -> str: ...

    def heartbeat(self, v: Vehicle) -> tuple[int, int, int, int, int]:
        """(type, autopilot, base_mode, custom_mode, system_status)."""
        ...

    def handle(self, v: Vehicle, msg: Any) -> None: ...

    def on_mode_change(self, v: Vehicle, old: int, new: int) -> None: ...

    def demand(self, v: Vehicle, st: FdmState, dt: float) -> Demand: ...

    def ready_to_launch(self, v: Vehicle) -> bool: ...


class Vehicle:
    """One aircraft: JSBSim + inner loops + arming + mode + outgoing MAVLink queues."""

    SUBSTEPS = 2  # JSBSim steps (1/120 s) per autopilot step (1/60 s)

    def __init__(self, cfg: VehicleConfig, personality: Personality) -> None:
        self.cfg = cfg
        self.p = personality
        self.origin = GeoOrigin(*cfg.home)
        # local tangent plane about home, linearised once from GeoOrigin (mm-accurate over
        # the few km a relay mission spans; the hot loop must not call numpy per tick)
        lat0, lon0, alt0 = cfg.home
        e0 = self.origin.to_enu(lat0, lon0, alt0)
        self._n_per_deg = float(self.origin.to_enu(lat0 + 1e-3, lon0, alt0)[1] - e0[1]) * 1e3
        self._e_per_deg = float(self.origin.to_enu(lat0, lon0 + 1e-3, alt0)[0] - e0[0]) * 1e3
        self.params: dict[str, float] = personality.default_params()
        for k, val in cfg.params.items():
            if k not in self.params:
                raise VehicleConfigError(f"unknown {personality.name} parameter {k!r}")
            if not math.isfinite(float(val)):
                raise VehicleConfigError(f"parameter {k} = {val!r} is not a finite number")
            self.params[k] = float(val)
        self.fdm = Fdm()
        self.fdm.set_seed(cfg.seed)
        self.fdm.set_wind(cfg.wind)
        self.loops = InnerLoops(self._limits())
        self.t_s = 0.0
        self.armed = False
        self.flying = False
        self.mode = personality.initial_mode()
        self.mode_since_s = 0.0
        self.outbox: deque[tuple[str, dict[str, Any]]] = deque()  # (message name, fields)
        self.last_setpoint_s = -1e9  # offboard/companion setpoint stream (PX4)
        self.last_gcs_heartbeat_s = -1e9
        self.reply_to = (0, 0)  # (system, component) of the message being handled
        self._early_mode = False
        self.loiter: LoiterTarget | None = None
        self.takeoff_alt_m = 50.0
        self.launched_s = -1e9
        self.ground_at = cfg.home  # where the aircraft stands when not flying
        self._gusts = sorted(cfg.gusts, key=lambda g: g.at_s)
        self._state: FdmState | None = None
        self.launch_heading_rad = math.radians(cfg.start_heading_deg)
        if cfg.start == "air":
            lat, lon = self.latlon_of(*cfg.start_offset_ne_m)
            self.fdm.start_trimmed(lat, lon, cfg.home[2] + cfg.start_alt_m,
                                   cfg.start_heading_deg, cfg.start_airspeed_m_s,
                                   ground_amsl_m=cfg.home[2])
            self.armed = True
            self.flying = True
            self.mode = personality.air_start_mode(self)
            st = self.state()
            self.loiter = self.loiter_here(st)
            self.fdm.set_seed(cfg.seed)  # the trim may have drawn random numbers

    # --- params ----------------------------------------------------------------------------
    def _limits(self) -> Limits:
        p = self.params
        return Limits(
            roll_max_rad=math.radians(p.get("ROLL_LIMIT_DEG", p.get("FW_R_LIM", 45.0))),
            pitch_max_rad=math.radians(p.get("PTCH_LIM_MAX_DEG", p.get("FW_P_LIM_MAX", 20.0))),
            pitch_min_rad=math.radians(p.get("PTCH_LIM_MIN_DEG", p.get("FW_P_LIM_MIN", -25.0))),
            climb_max_m_s=p.get("TECS_CLMB_MAX", p.get("FW_T_CLMB_MAX", 5.0)),
            sink_max_m_s=p.get("TECS_SINK_MAX", p.get("FW_T_SINK_MAX", 5.0)),
            airspeed_min_m_s=p.get("AIRSPEED_MIN", p.get("FW_AIRSPD_MIN", 10.0)),
            airspeed_max_m_s=p.get("AIRSPEED_MAX", p.get("FW_AIRSPD_MAX", 30.0)),
        )

    def set_param(self, name: str, value: float) -> bool:
        if name not in self.params or not math.isfinite(value):
            return False
        self.params[name] = float(value)
        self.loops.limits = self._limits()
        return True

    # --- messages out ------------------------------------------------------------------------
    def send(self, name: str, **fields: Any) -> None:
        self.outbox.append((name, fields))

    def ack(self, command: int, result: int) -> None:
        self.send("COMMAND_ACK", command=command, result=result,
                  target_system=self.reply_to[0], target_component=self.reply_to[1])

    def statustext(self, severity: int, text: str) -> None:
        self.send("STATUSTEXT", severity=severity, text=text[:50].encode())

    # --- state ---------------------------------------------------------------------------------
    def state(self) -> FdmState:
        if self._state is None:
            if self.flying:
                self._state = self.fdm.state()
            else:
                h = self.ground_at
                self._state = FdmState(
                    t_s=self.t_s, lat_deg=h[0], lon_deg=h[1], alt_amsl_m=h[2], alt_agl_m=0.0,
                    v_north_m_s=0.0, v_east_m_s=0.0, v_down_m_s=0.0, roll_rad=0.0,
                    pitch_rad=0.0, yaw_rad=self.launch_heading_rad, p_rad_s=0.0, q_rad_s=0.0,
                    r_rad_s=0.0, airspeed_m_s=0.0, alpha_rad=0.0, beta_rad=0.0,
                    throttle=0.0, rpm=0.0)
        return self._state

    def ne_of(self, st: FdmState) -> tuple[float, float]:
        return self.ne_of_latlon(st.lat_deg, st.lon_deg)

    def ne_of_latlon(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        h = self.cfg.home
        return (lat_deg - h[0]) * self._n_per_deg, (lon_deg - h[1]) * self._e_per_deg

    def latlon_of(self, north_m: float, east_m: float) -> tuple[float, float]:
        h = self.cfg.home
        return h[0] + north_m / self._n_per_deg, h[1] + east_m / self._e_per_deg

    @property
    def home_alt_amsl_m(self) -> float:
        return self.cfg.home[2]

    # --- modes and arming ------------------------------------------------------------------------
    def set_mode(self, mode: int) -> None:
        if self.t_s < self.cfg.boot_mode_reset_s:
            self._early_mode = True
        old = self.mode
        self.mode = mode
        self.mode_since_s = self.t_s
        self.p.on_mode_change(self, old, mode)

    def booted(self) -> bool:
        return self.t_s >= self.cfg.boot_delay_s

    def loiter_here(self, st: FdmState, radius_m: float | None = None) -> LoiterTarget:
        n, e = self.ne_of(st)
        r = radius_m if radius_m is not None else self.params.get(
            "WP_LOITER_RAD", self.params.get("NAV_LOITER_RAD", 60.0))
        return LoiterTarget(n, e, max(st.alt_amsl_m, self.home_alt_amsl_m + 20.0), abs(r))

    # --- guidance building blocks ------------------------------------------------------------------
    def bank_limit(self) -> float:
        return self.loops.limits.roll_max_rad

    def loiter_demand(self, st: FdmState, tgt: LoiterTarget, airspeed: float) -> Demand:
        n, e = self.ne_of(st)
        if getattr(self.p, "LOITER_LAW", "") == "l1":
            bank = l1_loiter_bank(n - tgt.north_m, e - tgt.east_m, st.v_north_m_s,
                                  st.v_east_m_s, tgt.radius_m, tgt.ccw, self.bank_limit(),
                                  self.params.get("NAVL1_PERIOD", 17.0),
                                  self.params.get("NAVL1_DAMPING", 0.75))
        else:
            bank = loiter_bank(n - tgt.north_m, e - tgt.east_m, st.v_north_m_s, st.v_east_m_s,
                               tgt.radius_m, tgt.ccw, self.bank_limit(), airspeed)
        return Demand(bank_rad=bank, airspeed_m_s=airspeed, alt_amsl_m=tgt.alt_amsl_m)

    def course_bank(self, st: FdmState, course_target_rad: float, bank_limit_rad: float,
                    use_heading: bool = False) -> float:
        now = st.yaw_rad if use_heading or st.groundspeed_m_s < 3.0 else st.course_rad
        return heading_bank(wrap_pi(course_target_rad - now),
                            min(bank_limit_rad, self.bank_limit()))

    def takeoff_demand(self, st: FdmState) -> Demand:
        bank = self.course_bank(st, self.launch_heading_rad, math.radians(10.0))
        return Demand(bank_rad=bank, airspeed_m_s=max(st.airspeed_m_s, 16.0),
                      pitch_rad=math.radians(12.0), throttle=1.0)

    # --- the step ---------------------------------------------------------------------------------
    def launch(self) -> None:
        """Catapult/hand launch: the aircraft leaves the ground at 15 m/s, 2 m up."""
        h = self.ground_at
        self.fdm.reset(h[0], h[1], h[2] + 2.0, math.degrees(self.launch_heading_rad), 15.0,
                       ground_amsl_m=h[2], throttle=1.0, alpha_rad=0.05)
        self.fdm.set_wind(self.cfg.wind)
        self.fdm.set_seed(self.cfg.seed)
        self.loops.reset()
        self.flying = True
        self.launched_s = self.t_s
        self._state = None

    def step(self, t_s: float, dt_s: float) -> None:
        self.t_s = t_s
        if self._early_mode and t_s >= self.cfg.boot_mode_reset_s:
            # as real ArduPlane can: a mode set in the first seconds after boot is replaced
            # by the initial mode when the boot finishes
            self._early_mode = False
            self.set_mode(self.p.initial_mode())
        while self._gusts and t_s >= self._gusts[0].at_s:
            self.fdm.gust(self._gusts.pop(0))  # scenario gusts, in simulator time
        if not self.flying:
            self._state = None
            if self.armed and self.p.ready_to_launch(self):
                self.launch()
            else:
                return
        st = self.state()
        d = self.p.demand(self, st, dt_s)
        if not self.armed:
            d.motor_off = True
        c = self.loops.step(st, d, dt_s)
        self.fdm.set_controls(c.aileron, c.elevator, c.rudder, c.throttle)
        self.fdm.step(self.SUBSTEPS)
        self._state = None
        st = self.state()
        if st.alt_agl_m < 0.3 and self.t_s - self.launched_s > 2.0 and st.climb_m_s <= 0.0:
            self.crash(st, "Landed (crash) - disarmed")

    def crash(self, st: FdmState | None, text: str) -> None:
        """Stop flying where it is (or at its last known point): disarmed, on the ground."""
        if st is not None:
            self.ground_at = (st.lat_deg, st.lon_deg, self.cfg.home[2])
        self.launch_heading_rad = st.yaw_rad if st is not None else self.launch_heading_rad
        self.flying = False
        self.armed = False
        self._state = None
        self.statustext(2, text)


def clamp_airspeed(v: Vehicle, value: float) -> float:
    lim = v.loops.limits
    return clip(value, lim.airspeed_min_m_s, lim.airspeed_max_m_s)


@dataclass(frozen=True, slots=True)
class Cmd:
    """COMMAND_LONG or COMMAND_INT, normalised. For COMMAND_LONG, x/y/z are param5..7 and the
    frame is GLOBAL_RELATIVE_ALT (ArduPilot converts COMMAND_LONG the same way)."""

    command: int
    p1: float
    p2: float
    p3: float
    p4: float
    x: float
    y: float
    z: float
    frame: int
    is_int: bool


def ip(x: float, default: int = -1) -> int:
    """A command parameter as an int; NaN, inf or absurd values give ``default``."""
    return int(x) if math.isfinite(x) and abs(x) < 2.0**31 else default


def cmd_from(msg: Any) -> Cmd | None:
    kind = msg.get_type()
    if kind == "COMMAND_LONG":
        return Cmd(msg.command, msg.param1, msg.param2, msg.param3, msg.param4, msg.param5,
                   msg.param6, msg.param7, 3, False)
    if kind == "COMMAND_INT":
        return Cmd(msg.command, msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x),
                   float(msg.y), msg.z, msg.frame, True)
    return None


def euler_from_quaternion(q: Any) -> tuple[float, float, float]:
    w, x, y, z = (float(a) for a in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not math.isfinite(n) or n < 1e-6:
        raise ValueError("quaternion is zero or not finite")
    w, x, y, z = w / n, x / n, y / n, z / n
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw
