"""PX4 offboard adapter (fixed-wing), over pymavlink.

PX4 keeps OFFBOARD only while setpoints arrive faster than 2 Hz (COM_OF_LOSS_T), and cannot
take an airspeed through offboard setpoints, so this adapter streams at ``stream_hz``
(10-20 Hz) between the 2 Hz solves and holds speed itself:

- ``method="attitude"`` (default): ``SET_ATTITUDE_TARGET`` type_mask 0x07 (attitude +
  thrust; PX4 SITL tracks it within ~0.2 deg and thrust is throttle directly). These
  setpoints bypass PX4's own TECS, so the adapter does its job (measured in SITL, see
  docs/results.md):
  roll = -atan(v w_eff / g) (CCW course rate -> left wing down) with the course-rate loop;
  after every engagement (``engage``: a fresh or restarted companion, after a release or a
  hand-back) the roll slews from the *measured* bank (ATTITUDE roll) to that command at
  ``companion.engage_bank_rate_deg_s`` at most (:class:`BankSlew`, as the ArduPlane adapter):
  the first setpoint within rate x stream period of the aircraft's bank (2 deg at 20 deg/s and
  10 Hz), each later one within rate x dt of the one before; then setpoints pass unchanged.
  The course-rate integral is held at zero while the slew limits the roll;
  pitch = asin(climb / v) + the trim pitch at this airspeed and bank (:func:`trim_pitch`: the
  angle of attack grows as n / v^2; a fixed trim made a slow, banked plane sink and stop
  turning) + a PI height loop on z_ref(t) = z at the command + climb (t - t_cmd) - a speed
  term (too fast noses up, too slow noses down, as TECS trades height for speed: at idle
  only drag slows the plane); thrust = a feed-forward in commanded airspeed, climb and the
  turn's induced drag + a PI speed loop that does not wind up at a saturated throttle.
  The speed aimed at is kept above airspeed_min x sqrt(load factor) (what PX4's TECS does
  in a bank). PX4 does nothing against a stall here, so the adapter does: below the
  envelope's minimum airspeed it pitches no higher than level and opens the throttle.
- ``method="position"``: ``SET_POSITION_TARGET_GLOBAL_INT`` position + velocity at the plan's
  point ``lookahead_s`` ahead (PX4 flies position and position+velocity setpoints; velocity
  alone keeps OFFBOARD but is ignored, measured).

Pilot authority: the operator enables control by switching PX4 to OFFBOARD (QGroundControl's
mode menu, or ``DO_SET_MODE 1 6``). So that the switch is possible, ``prime`` streams, while
the companion waits, an attitude + thrust setpoint holding what the aircraft does (PX4
ignores it outside OFFBOARD; at the switch it changes nothing), and in OFFBOARD without a
command a position setpoint latched where the vehicle was (PX4 loiters there). Leaving
OFFBOARD releases the companion at once. ``hold`` hands back:
DO_ORBIT at the orbit centre (radius -r: counter-clockwise, as the NMPC flies; fixed-wing PX4
makes it Hold), then DO_SET_MODE AUTO.LOITER.
"""

from __future__ import annotations

import math

from pymavlink import mavutil

from companion.adapters.base import (
    BankSlew,
    CommandRefused,
    Envelope,
    MavlinkPort,
    Sent,
    TurnRateLoop,
    euler_to_quaternion,
    hold_target,
    plan_climb_rate,
)
from companion.datatypes import GuidanceCommand, Orbit, VehicleState
from companion.frames import GeoOrigin, course_rate_to_roll, course_to_heading_deg, enu_to_ned
from companion.mavlink_telemetry import px4_custom_mode
from companion.params import Params

mav = mavutil.mavlink

TYPE_MASK_ATTITUDE_THRUST = 0x07
# position + velocity, ignore acceleration (64|128|256), force (512), yaw (1024), yaw rate (2048)
TYPE_MASK_POS_VEL = 64 | 128 | 256 | 1024 | 2048
TYPE_MASK_POS_ONLY = TYPE_MASK_POS_VEL | 8 | 16 | 32
METHODS = ("attitude", "position")
DEFAULT_STREAM_HZ = 10.0  # setpoints between solves (preflight sizes COM_OF_LOSS_T on it)
PX4_MAIN_AUTO, PX4_AUTO_LOITER = 4, 3
HEIGHT_INTEG_M = 5.0  # climb-error integral clamp (m): ki_height x this = its pitch authority
SPEED_INTEG_M = 10.0  # speed-error integral clamp (m): ki_speed x this = its thrust authority
SPEED_INTEG_BAND_M_S = 2.0  # the speed integral runs only this close to the commanded speed
SPEED_PITCH_MAX_RAD = 0.08  # most pitch the speed error may add or take (~1.6 m/s at 20 m/s)


def load_factor(bank_rad: float) -> float:
    """Load factor of a level coordinated turn, 1 / cos(bank), capped at 4 (bank 75 deg)."""
    return min(1.0 / max(math.cos(bank_rad), 0.25), 4.0)


def trim_pitch(pitch_trim_rad: float, alpha_lift_rad: float, trim_airspeed_m_s: float,
               airspeed_m_s: float, bank_rad: float) -> float:
    """Pitch attitude above the flight-path angle that holds it at this airspeed and bank.

    The lift coefficient, so the angle of attack above zero lift, grows as n / v^2:
    alpha = alpha_trim - alpha_lift + alpha_lift n (v_trim / v)^2, and a banked plane's
    Euler pitch is gamma + alpha cos(bank). ``pitch_trim_rad`` is the level pitch at the
    trim airspeed, ``alpha_lift_rad`` the angle of attack above zero lift there (relay_uav
    in JSBSim: -0.006 and 0.078 rad at 20 m/s)."""
    v = max(airspeed_m_s, 1.0)
    c = math.cos(bank_rad)
    return (pitch_trim_rad - alpha_lift_rad) * c + alpha_lift_rad * (trim_airspeed_m_s / v) ** 2


class Px4Adapter:
    name = "px4"
    control_mode = "OFFBOARD"

    def __init__(
        self,
        port: MavlinkPort,
        params: Params,
        origin: GeoOrigin,
        *,
        method: str = "attitude",
        stream_hz: float = DEFAULT_STREAM_HZ,
        lookahead_s: float = 1.0,
        thrust_trim: float = 0.56,
        pitch_trim_rad: float = -0.006,
        trim_airspeed_m_s: float = 20.0,
        alpha_lift_rad: float = 0.078,
        thrust_per_m_s: float = 0.03,
        thrust_per_climb: float = 0.035,
        thrust_turn: float = 0.02,
        kp_speed: float = 0.08,
        ki_speed: float = 0.04,
        kp_height: float = 0.04,
        ki_height: float = 0.02,
        k_speed_pitch: float = 0.04,
    ) -> None:
        if method not in METHODS:
            raise ValueError(f"PX4 method {method!r} must be one of {METHODS}")
        if not 2.5 < stream_hz <= 50.0:
            raise ValueError(f"PX4 stream rate {stream_hz} Hz must be in (2.5, 50] (COM_OF_LOSS_T)")
        self.port = port
        self.params = params
        self.origin = origin
        self.method = method
        self.stream_period_s = 1.0 / stream_hz
        self.lookahead_s = lookahead_s
        if not (5.0 <= trim_airspeed_m_s <= 60.0 and 0.0 <= alpha_lift_rad <= 0.5):
            raise ValueError(f"PX4 trim airspeed {trim_airspeed_m_s} m/s must be in 5..60 and "
                             f"alpha_lift {alpha_lift_rad} rad in 0..0.5")
        self.thrust_trim = thrust_trim
        self.pitch_trim_rad = pitch_trim_rad
        self.trim_airspeed_m_s = trim_airspeed_m_s
        self.alpha_lift_rad = alpha_lift_rad
        self.thrust_per_m_s, self.thrust_per_climb = thrust_per_m_s, thrust_per_climb
        self.thrust_turn = thrust_turn
        self.kp_speed, self.ki_speed = kp_speed, ki_speed
        self.kp_height, self.ki_height = kp_height, ki_height
        self.k_speed_pitch = k_speed_pitch
        self.envelope = Envelope(params.envelope)
        self.loop = TurnRateLoop()
        # after every engagement the roll slews from the measured bank, as ArduPlane's does; a
        # setpoint stands one stream period, so the first is within rate x period of it
        self.slew = BankSlew(math.radians(params.companion.engage_bank_rate_deg_s),
                             self.stream_period_s)
        self.refused = 0
        self._cmd: GuidanceCommand | None = None
        self._w_eff = 0.0
        self._t_cmd = 0.0
        self._z_cmd = 0.0
        self._plan: tuple[tuple[float, float, float, float], ...] = ()
        self._speed_integ = 0.0
        self._height_integ = 0.0
        self._last_stream_s = -math.inf
        self._send_now = False
        self._prime_pos: tuple[float, float, float] | None = None

    def in_control(self, mode: str) -> bool:
        return mode == self.control_mode

    def engage(self, state: VehicleState, now_s: float) -> list[Sent]:
        """Fresh start in OFFBOARD: loops reset, and the roll slews from the measured bank."""
        self.loop.reset()
        self.slew.start()
        self._speed_integ = 0.0
        self._height_integ = 0.0
        self._prime_pos = None
        return []

    def release(self) -> None:
        self._cmd = None
        self._plan = ()
        self._prime_pos = None
        self.loop.reset()
        self.slew.stop()

    def prime(self, state: VehicleState, now_s: float) -> list[Sent]:
        """The setpoint stream OFFBOARD needs while the companion does not command.

        Outside OFFBOARD (waiting for the operator's switch): an attitude + thrust setpoint
        that holds what the aircraft is doing (its measured bank, the pitch for its path
        angle, speed and bank, the thrust's feed-forward), so the switch changes nothing
        until the first command. A position setpoint here made PX4 fly to it at the switch:
        latched while the aircraft flew on, it was up to a loiter circle behind, and PX4
        turned hard for it (measured in SITL: 54 deg of bank the wrong way, about 75 m off
        the orbit when the convoy started). In OFFBOARD without a command (no track yet, say): a position setpoint
        latched where the vehicle first was, so PX4 loiters there instead of holding an
        attitude for as long as the companion waits."""
        self._cmd = None
        if now_s - self._last_stream_s < 0.95 * self.stream_period_s:
            return []
        if not self.in_control(state.mode):
            self._prime_pos = None  # a later wait in OFFBOARD latches afresh
            sent = self._hold_attitude(state)  # CommandRefused on a bad state: nothing sent
            self._last_stream_s = now_s
            return [sent]
        if self._prime_pos is None:
            self._prime_pos = (state.x_m, state.y_m, state.z_m)
        self._last_stream_s = now_s
        try:
            return [self._send_position(self._prime_pos, (0.0, 0.0, 0.0), TYPE_MASK_POS_ONLY, [])]
        except CommandRefused:
            self._prime_pos = None  # never latch a bad position: the next state is tried
            self.refused += 1
            raise

    def _hold_attitude(self, s: VehicleState) -> Sent:
        """Attitude + thrust that keep the aircraft's measured bank, path angle and speed."""
        clamped: list[str] = []
        try:
            Envelope.check(airspeed=s.airspeed_m_s, chi=s.chi_rad)
        except CommandRefused:
            self.refused += 1
            raise
        # an unknown bank or path angle is taken as level (as the bank slew takes it)
        bank = s.bank_rad if math.isfinite(s.bank_rad) else 0.0
        gamma = max(-1.2, min(1.2, s.gamma_rad)) if math.isfinite(s.gamma_rad) else 0.0
        env = self.params.envelope
        v_wing = max(s.airspeed_m_s, env.airspeed_min_m_s)
        roll = self.envelope.bank(bank, clamped)
        pitch = gamma + trim_pitch(self.pitch_trim_rad, self.alpha_lift_rad,
                                   self.trim_airspeed_m_s, v_wing, roll)
        if s.airspeed_m_s < env.airspeed_min_m_s:
            pitch = min(pitch, 0.0)
            clamped.append("stall_guard")
        pitch = self.envelope.pitch(pitch, s.airspeed_m_s, clamped)
        climb = s.airspeed_m_s * math.sin(gamma)
        thrust = self._thrust_feed_forward(v_wing, climb, load_factor(roll), v_wing)
        thrust = 1.0 if "stall_guard" in clamped else min(max(thrust, 0.0), 1.0)
        yaw = math.radians(course_to_heading_deg(s.chi_rad))
        Envelope.check(roll=roll, pitch=pitch, yaw=yaw, thrust=thrust)
        self.port.set_attitude_target(TYPE_MASK_ATTITUDE_THRUST,
                                      euler_to_quaternion(roll, pitch, yaw), thrust)
        return Sent("attitude_thrust", {"roll_rad": roll, "pitch_rad": pitch, "thrust": thrust,
                                        "bank_measured_rad": s.bank_rad, "prime": 1.0},
                    tuple(clamped))

    def command(self, cmd: GuidanceCommand, state: VehicleState, now_s: float,
                plan_xyz_t: tuple[tuple[float, float, float, float], ...] = ()) -> list[Sent]:
        try:
            Envelope.check(airspeed=cmd.airspeed_m_s, turn_rate=cmd.turn_rate_rad_s,
                           climb=cmd.climb_rate_m_s, state_z=state.z_m,
                           state_v=state.airspeed_m_s)
            for p in plan_xyz_t:
                Envelope.check(t=p[0], x=p[1], y=p[2], z=p[3])
        except CommandRefused:
            self.refused += 1
            self._cmd = None
            raise
        self._cmd = cmd
        self._w_eff = self.loop.effective(cmd.turn_rate_rad_s, state.turn_rate_rad_s, now_s)
        self._t_cmd = now_s
        self._z_cmd = state.z_m
        self._plan = plan_xyz_t
        self._send_now = True  # a fresh command goes out at once, whatever the stream rate
        return self.stream(state, now_s)

    def stream(self, state: VehicleState | None, now_s: float) -> list[Sent]:
        """The 10-20 Hz setpoint between solves (nothing without a command or a state)."""
        cmd = self._cmd
        if cmd is None or state is None or (
                not self._send_now and now_s - self._last_stream_s < 0.95 * self.stream_period_s):
            return []
        if now_s - self._t_cmd > 2.0:  # no fresh command for 2 s: stop (PX4 fails safe)
            self._cmd = None
            return []
        if not all(math.isfinite(v) for v in (state.x_m, state.y_m, state.z_m, state.chi_rad,
                                              state.airspeed_m_s, now_s)):
            self.refused += 1  # a non-finite state: nothing sent, no loop state poisoned
            return []
        dt = max(0.0, now_s - self._last_stream_s) if math.isfinite(self._last_stream_s) else 0.0
        self._last_stream_s = now_s
        self._send_now = False
        if self.method == "position" and self._plan:
            return [self._stream_position(cmd, now_s)]
        return [self._stream_attitude(cmd, state, now_s, min(dt, 0.5))]

    def _stream_attitude(self, cmd: GuidanceCommand, s: VehicleState, now_s: float,
                         dt: float) -> Sent:
        clamped: list[str] = []
        env = self.params.envelope
        v = max(s.airspeed_m_s, 1.0)
        v_wing = max(v, env.airspeed_min_m_s)
        roll = self.envelope.bank(course_rate_to_roll(self._w_eff, v_wing), clamped)
        roll, slewed = self.slew.limit(roll, s.bank_rad, now_s)
        if slewed:
            clamped.append("bank_slew")  # in the tick log's "clamped" of what is sent
            self.loop.reset()  # no course-rate wind-up while the aircraft lags the slew on purpose
            roll = self.envelope.bank(roll, clamped)  # the measured bank may be beyond it
        n = load_factor(roll)
        # PX4's TECS keeps a banked plane above stall x sqrt(load factor); offboard attitude
        # setpoints bypass it, so the adapter does the same to the speed it aims at
        v_floor = env.airspeed_min_m_s * math.sqrt(n)
        v_cmd = self.envelope.airspeed(cmd.airspeed_m_s, clamped)
        if v_cmd < v_floor:
            v_cmd = self.envelope.airspeed(v_floor, clamped)  # never above the envelope
            clamped.append("turn_min_airspeed")
        climb = self.envelope.climb(plan_climb_rate(cmd, self._plan), clamped)
        age = min(now_s - self._t_cmd, 1.0)
        z_err = self._z_cmd + climb * age - s.z_m
        # the climb-rate error's integral (a height error that each command does not reset):
        # it takes out what the trim pitch model misses
        climb_meas = s.ground_speed_m_s * math.tan(max(-1.2, min(1.2, s.gamma_rad)))
        if math.isfinite(climb_meas):  # a bad measurement never poisons the integral
            self._height_integ = min(max(self._height_integ + (climb - climb_meas) * dt,
                                         -HEIGHT_INTEG_M), HEIGHT_INTEG_M)
        gamma = math.asin(max(-1.0, min(1.0, climb / v_wing)))
        pitch = gamma + trim_pitch(self.pitch_trim_rad, self.alpha_lift_rad,
                                   self.trim_airspeed_m_s, v_wing, roll) \
            + self.kp_height * z_err + self.ki_height * self._height_integ
        err = v_cmd - s.airspeed_m_s
        thrust = self._thrust_feed_forward(v_cmd, climb, n, v_wing) \
            + self.kp_speed * err + self.ki_speed * self._speed_integ
        # the speed integral stops growing while the throttle is saturated its way (no wind-up)
        # and only near the commanded speed (a big step is the P term's: no overshoot)
        excess = thrust - min(max(thrust, 0.0), 1.0)
        if abs(err) < SPEED_INTEG_BAND_M_S and (excess == 0.0 or (excess > 0.0) != (err > 0.0)):
            self._speed_integ = min(max(self._speed_integ + err * dt, -SPEED_INTEG_M), SPEED_INTEG_M)
        # and the pitch trades height for speed as TECS does (the throttle alone is slow:
        # drag is all that slows a plane at idle): too fast noses up, too slow noses down
        pitch -= max(-SPEED_PITCH_MAX_RAD, min(SPEED_PITCH_MAX_RAD, self.k_speed_pitch * err))
        if s.airspeed_m_s < env.airspeed_min_m_s:  # stall guard: PX4 will not do it for us
            pitch = min(pitch, 0.0)
            thrust = 1.0
            clamped.append("stall_guard")
        pitch = self.envelope.pitch(pitch, v, clamped)
        thrust = min(max(thrust, 0.0), 1.0)
        yaw = math.radians(course_to_heading_deg(s.chi_rad))
        Envelope.check(roll=roll, pitch=pitch, yaw=yaw, thrust=thrust)  # last look before the wire
        self.port.set_attitude_target(TYPE_MASK_ATTITUDE_THRUST,
                                      euler_to_quaternion(roll, pitch, yaw), thrust)
        # (the measured bank beside the roll sent, for the log, as the ArduPlane adapter's)
        return Sent("attitude_thrust", {"roll_rad": roll, "pitch_rad": pitch, "thrust": thrust,
                                        "airspeed_cmd_m_s": v_cmd,
                                        "bank_measured_rad": s.bank_rad}, tuple(clamped))

    def _thrust_feed_forward(self, v_aim: float, climb: float, n: float, v_wing: float) -> float:
        """Throttle for this airspeed, climb and the turn's induced drag (load factor n)."""
        vt = self.trim_airspeed_m_s
        return self.thrust_trim + self.thrust_per_m_s * (v_aim - vt) \
            + self.thrust_per_climb * climb + self.thrust_turn * (n * n - 1.0) * (vt / v_wing) ** 2

    def _stream_position(self, cmd: GuidanceCommand, now_s: float) -> Sent:
        clamped: list[str] = []
        plan = self._plan
        t_look = now_s + self.lookahead_s
        ts = [p[0] for p in plan]
        i = max(1, min(len(plan) - 1, next((k for k, t in enumerate(ts) if t >= t_look),
                                           len(plan) - 1)))
        pos: tuple[float, ...]
        vel: tuple[float, ...]
        if len(plan) == 1:
            pos = plan[0][1:]
            vel = (0.0, 0.0, 0.0)
        else:
            a, b = plan[i - 1], plan[i]
            span = max(b[0] - a[0], 1e-6)
            f = min(max((t_look - a[0]) / span, 0.0), 1.5)
            pos = tuple(a[k] + f * (b[k] - a[k]) for k in (1, 2, 3))
            vel = tuple((b[k] - a[k]) / span for k in (1, 2, 3))
        horiz = math.hypot(vel[0], vel[1])
        speed = self.envelope.airspeed(horiz, clamped) if horiz > 0.1 else horiz
        scale = speed / horiz if horiz > 0.1 else 1.0
        vz = self.envelope.climb(vel[2], clamped)
        return self._send_position((pos[0], pos[1], pos[2]),
                                   (vel[0] * scale, vel[1] * scale, vz), TYPE_MASK_POS_VEL,
                                   clamped)

    def _send_position(self, pos_enu: tuple[float, float, float],
                       vel_enu: tuple[float, float, float], mask: int,
                       clamped: list[str]) -> Sent:
        Envelope.check_position(x=pos_enu[0], y=pos_enu[1], z=pos_enu[2])
        Envelope.check(vx=vel_enu[0], vy=vel_enu[1], vz=vel_enu[2])
        lat, lon, alt_mm = self.origin.enu_to_mavlink(pos_enu)
        vn = enu_to_ned(vel_enu)
        vel_ned = (float(vn[0]), float(vn[1]), float(vn[2]))
        self.port.set_position_target_global_int(mask, lat, lon, alt_mm / 1000.0, vel_ned)
        return Sent("position_target", {"x_m": pos_enu[0], "y_m": pos_enu[1], "z_m": pos_enu[2],
                                        "vn_m_s": vel_ned[0], "ve_m_s": vel_ned[1],
                                        "vd_m_s": vel_ned[2]}, tuple(clamped))

    def hold(self, orbit: Orbit, state: VehicleState | None, now_s: float) -> list[Sent]:
        """Hand back: PX4 Hold (AUTO.LOITER) at the last orbit centre."""
        self.release()
        lat, lon, alt_m = hold_target(self.origin, orbit)
        # fixed-wing DO_ORBIT is Hold about the point (Commander switches to AUTO.LOITER) with
        # radius |param1|, counter-clockwise for param1 < 0, like the NMPC's orbits; PX4's
        # DO_REPOSITION would loiter clockwise at NAV_LOITER_RAD (it takes neither from it)
        self.port.command_int(mav.MAV_CMD_DO_ORBIT, mav.MAV_FRAME_GLOBAL, -orbit.radius_m,
                              math.nan, math.nan, math.nan, lat, lon, alt_m)
        self.port.command_long(mav.MAV_CMD_DO_SET_MODE,
                               float(mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED),
                               float(PX4_MAIN_AUTO), float(PX4_AUTO_LOITER))
        return [Sent("orbit_and_hold", {"lat_e7": float(lat), "lon_e7": float(lon),
                                        "alt_amsl_m": alt_m, "radius_m": -orbit.radius_m,
                                        "custom_mode": float(px4_custom_mode(4, 3))})]
