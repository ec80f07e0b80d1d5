"""Inner loops of the emulated autopilot: bank, pitch, throttle and a TECS-like energy
controller that turns (height or climb-rate demand, airspeed demand) into (pitch, throttle).

Pure functions of the state they are given plus small integrator states; no I/O. Gains are
tuned on ``sim/aircraft/relay_uav`` (see ``relay-sim characterise`` for the achieved time
constants).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

from sim.fdm import FdmState, G

# Throttle needed for level flight against true airspeed (from Fdm.trim_level on relay_uav).
_THR_TRIM = ((10.0, 0.36), (12.0, 0.35), (15.0, 0.388), (20.0, 0.581), (25.0, 0.721),
             (30.0, 0.897), (33.0, 1.0))


def clip(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


def wrap_pi(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def throttle_trim(airspeed_m_s: float) -> float:
    t = _THR_TRIM
    if airspeed_m_s <= t[0][0]:
        return t[0][1]
    for (v0, u0), (v1, u1) in itertools.pairwise(t):
        if airspeed_m_s <= v1:
            return u0 + (u1 - u0) * (airspeed_m_s - v0) / (v1 - v0)
    return t[-1][1]


@dataclass(frozen=True, slots=True)
class Limits:
    roll_max_rad: float = math.radians(45.0)  # ROLL_LIMIT_DEG
    pitch_max_rad: float = math.radians(20.0)  # PTCH_LIM_MAX_DEG
    pitch_min_rad: float = math.radians(-25.0)  # PTCH_LIM_MIN_DEG
    climb_max_m_s: float = 5.0  # TECS_CLMB_MAX
    sink_max_m_s: float = 5.0  # TECS_SINK_MAX
    airspeed_min_m_s: float = 10.0
    airspeed_max_m_s: float = 30.0
    accel_max_m_s2: float = 3.0  # speed-demand slew limit


@dataclass(frozen=True, slots=True)
class Controls:
    aileron: float
    elevator: float
    rudder: float
    throttle: float


@dataclass(slots=True)
class Demand:
    """What a flight mode asks of the inner loops this step.

    Lateral: ``bank_rad`` (already limited). Longitudinal: either ``pitch_rad`` (forced) or a
    TECS demand given by ``alt_amsl_m`` (height target) or ``climb_m_s`` (rate), plus
    ``airspeed_m_s``. ``throttle`` (0..1) forces throttle and bypasses TECS' throttle.
    ``rudder`` forces the rudder (ArduPlane routes an external yaw straight to it).
    """

    bank_rad: float = 0.0
    airspeed_m_s: float = 20.0
    alt_amsl_m: float | None = None
    climb_m_s: float | None = None
    pitch_rad: float | None = None
    throttle: float | None = None
    rudder: float | None = None
    motor_off: bool = False


class InnerLoops:
    """Bank -> aileron, pitch -> elevator, TECS -> (pitch, throttle), turn coordination."""

    def __init__(self, limits: Limits | None = None) -> None:
        self.limits = limits or Limits()
        self.reset()

    def reset(self) -> None:
        self._i_roll = 0.0
        self._i_yaw = 0.0
        self._i_pitch = 0.0
        self._i_ste = 0.0
        self._i_seb = 0.0
        self._v_dem = None  # type: float | None
        self._v_prev = None  # type: float | None
        self._vdot_f = 0.0
        self.last_climb_dem_m_s = 0.0
        self.last_pitch_dem_rad = 0.0

    # --- TECS ------------------------------------------------------------------------------
    def tecs(self, st: FdmState, d: Demand, dt: float) -> tuple[float, float]:
        """(pitch demand rad, throttle 0..1) from height/climb and airspeed demands."""
        lim = self.limits
        v = max(st.airspeed_m_s, 3.0)
        v_target = clip(d.airspeed_m_s, lim.airspeed_min_m_s, lim.airspeed_max_m_s)
        if self._v_dem is None:
            self._v_dem = v
        step = lim.accel_max_m_s2 * dt
        self._v_dem += clip(v_target - self._v_dem, -step, step)
        v_dem = self._v_dem
        if self._v_prev is None:
            self._v_prev = v
        vdot = (v - self._v_prev) / dt
        self._v_prev = v
        self._vdot_f += (vdot - self._vdot_f) * min(1.0, dt / 0.15)

        if d.climb_m_s is not None:
            hdot_dem = d.climb_m_s
        elif d.alt_amsl_m is not None:
            hdot_dem = 0.6 * (d.alt_amsl_m - st.alt_amsl_m)
        else:
            hdot_dem = 0.0
        hdot_dem = clip(hdot_dem, -lim.sink_max_m_s, lim.climb_max_m_s)
        self.last_climb_dem_m_s = hdot_dem
        vdot_dem = clip(2.0 * (v_dem - v), -lim.accel_max_m_s2, lim.accel_max_m_s2)
        hdot = st.climb_m_s

        # total energy rate (per unit weight x g) -> throttle
        ste_err = (G * hdot_dem + v * vdot_dem) - (G * hdot + v * self._vdot_f)
        self._i_ste = clip(self._i_ste + 0.004 * ste_err * dt, -0.3, 0.3)
        thr_ff = throttle_trim(v_dem) + 0.035 * hdot_dem + 0.02 * vdot_dem
        thr = clip(thr_ff + 0.012 * ste_err + self._i_ste, 0.0, 1.0)

        # energy balance -> pitch (speed weighted 1:1 with height)
        seb_err = (G * hdot_dem - v * vdot_dem) - (G * hdot - v * self._vdot_f)
        self._i_seb = clip(self._i_seb + 0.02 * seb_err / (G * v) * dt, -0.2, 0.2)
        alpha_ff = st.alpha_rad
        gamma_dem = math.asin(clip(hdot_dem / v, -0.9, 0.9))
        pitch = gamma_dem + alpha_ff + 0.6 * seb_err / (G * v) + self._i_seb
        pitch = clip(pitch, lim.pitch_min_rad, lim.pitch_max_rad)
        return pitch, thr

    # --- attitude ----------------------------------------------------------------------------
    def step(self, st: FdmState, d: Demand, dt: float) -> Controls:
        lim = self.limits
        if d.pitch_rad is not None:
            pitch_dem = clip(d.pitch_rad, lim.pitch_min_rad, lim.pitch_max_rad)
            _, thr = self.tecs(st, d, dt)
        else:
            pitch_dem, thr = self.tecs(st, d, dt)
        if d.throttle is not None:
            thr = clip(d.throttle, 0.0, 1.0)
        if d.motor_off:
            thr = 0.0
        v = max(st.airspeed_m_s, 5.0)
        bank_dem = clip(d.bank_rad, -lim.roll_max_rad, lim.roll_max_rad)
        # gains scale with dynamic pressure (speed scaling as ArduPilot does, ref 20 m/s)
        sc = clip((20.0 / v) ** 2, 0.3, 3.0)

        # roll: P on angle + rate damping + slow integrator for the propeller torque
        e_roll = bank_dem - st.roll_rad
        self._i_roll = clip(self._i_roll + 3.0 * e_roll * dt, -0.4, 0.4)
        aileron = sc * (4.0 * e_roll - 0.25 * st.p_rad_s) + self._i_roll

        # pitch (elevator positive = nose down): P + q damping + integrator + turn comp.
        self.last_pitch_dem_rad = pitch_dem
        e_pitch = pitch_dem - st.pitch_rad
        cphi = max(math.cos(st.roll_rad), 0.5)
        q_turn = G / v * math.sin(st.roll_rad) * math.tan(st.roll_rad) if cphi > 0 else 0.0
        self._i_pitch = clip(self._i_pitch + 0.8 * e_pitch * dt, -0.4, 0.4)
        elevator = -sc * (1.6 * e_pitch - 0.25 * (st.q_rad_s - q_turn)) - self._i_pitch - 0.09

        # turn coordination: cancel sideslip and yaw-rate error (rudder + yaws nose left)
        r_dem = G / v * math.sin(st.roll_rad)
        self._i_yaw = clip(self._i_yaw - 6.0 * st.beta_rad * dt, -0.6, 0.6)
        rudder = sc * (-3.0 * st.beta_rad + 0.3 * (st.r_rad_s - r_dem)) + self._i_yaw
        if d.rudder is not None:
            rudder = clip(d.rudder, -1.0, 1.0)
        return Controls(clip(aileron, -1, 1), clip(elevator, -1, 1), clip(rudder, -1, 1), thr)


# --- lateral guidance helpers ------------------------------------------------------------------
def heading_bank(course_err_rad: float, bank_limit_rad: float, gain: float = 1.2) -> float:
    """Bank demand that turns towards a course/heading error (saturated at the limit)."""
    return clip(gain * course_err_rad, -bank_limit_rad, bank_limit_rad)


def loiter_bank(
    north_m: float, east_m: float, v_north: float, v_east: float,
    radius_m: float, ccw: bool, bank_limit_rad: float, airspeed_m_s: float,
) -> float:
    """Bank to fly a circle of ``radius_m`` about the origin; (north, east) from its centre."""
    d = math.hypot(north_m, east_m)
    gs = max(math.hypot(v_north, v_east), 3.0)
    course = math.atan2(v_east, v_north)
    if d > 2.5 * radius_m:
        # far away: head for the tangent point
        bearing_to_centre = math.atan2(-east_m, -north_m)
        off = math.asin(clip(radius_m / d, -1.0, 1.0))
        desired = bearing_to_centre + (off if ccw else -off)
        return heading_bank(wrap_pi(desired - course), bank_limit_rad)
    radial = math.atan2(east_m, north_m)  # bearing from centre to us
    sign = -1.0 if ccw else 1.0  # clockwise: tangent = radial + 90 deg
    tangent = radial + sign * math.pi / 2.0
    # inward correction grows with the radial error (a smooth capture law)
    corr = math.atan(1.2 * (d - radius_m) / max(radius_m, 10.0))
    desired = tangent + sign * corr
    ff = math.atan(gs * gs / (G * max(radius_m, 10.0))) * sign
    return clip(ff + 1.5 * wrap_pi(desired - course), -bank_limit_rad, bank_limit_rad)


def l1_loiter_bank(
    north_m: float, east_m: float, v_north: float, v_east: float,
    radius_m: float, ccw: bool, bank_limit_rad: float,
    period_s: float = 17.0, damping: float = 0.75,
) -> float:
    """ArduPilot's L1 loiter law (AP_L1_Control::update_loiter, NAVL1_PERIOD/_DAMPING):
    L1 capture outside the circle, PD on the radial error plus the centripetal term on it.
    (north, east) from the circle's centre; returns the bank demand."""
    direction = -1.0 if ccw else 1.0
    omega = 2.0 * math.pi / period_s
    kx, kv = omega * omega, 2.0 * damping * omega
    k_l1 = 4.0 * damping * damping
    gs = max(math.hypot(v_north, v_east), 1.0)
    l1_dist = damping * period_s * gs / math.pi
    d = math.hypot(north_m, east_m)
    if d > 0.1:
        un, ue = north_m / d, east_m / d
    else:
        un, ue = (v_north / gs, v_east / gs)
    xtrack_vel_cap = un * v_east - ue * v_north  # A_air_unit x groundspeed
    ltrack_vel_cap = -(v_north * un + v_east * ue)
    nu = clip(math.atan2(xtrack_vel_cap, ltrack_vel_cap), -math.pi / 2, math.pi / 2)
    acc_cap = k_l1 * gs * gs / l1_dist * math.sin(nu)
    xtrack_vel_circ = -ltrack_vel_cap
    xtrack_err_circ = d - radius_m
    acc_pd = xtrack_err_circ * kx + xtrack_vel_circ * kv
    vel_tangent = xtrack_vel_cap * direction
    if ltrack_vel_cap < 0.0 and vel_tangent < 0.0:
        acc_pd = max(acc_pd, 0.0)
    acc_ctr = vel_tangent * vel_tangent / max(0.5 * radius_m, radius_m + xtrack_err_circ)
    acc_circ = direction * (acc_pd + acc_ctr)
    if xtrack_err_circ > 0.0 and direction * acc_cap < direction * acc_circ:
        acc = acc_cap
    else:
        acc = acc_circ
    return clip(math.atan(acc / G), -bank_limit_rad, bank_limit_rad)
