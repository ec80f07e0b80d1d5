"""ArduPlane GUIDED adapter: speed, turn rate and climb as ArduPlane really accepts them.

- speed: ``MAV_CMD_GUIDED_CHANGE_SPEED`` (COMMAND_INT, airspeed type, m/s, param3 = 0 for
  ArduPlane's own acceleration). Re-sent when it changes by more than 0.25 m/s, at least every
  ``refresh_s``, and on every engagement (targets reset on every mode change).
- turn rate, ``turn="roll"`` (default): ``SET_ATTITUDE_TARGET`` with type_mask 198 (roll
  only; TECS keeps pitch and throttle, i.e. speed and height), q = (roll, 0, 0) (q's yaw goes
  to the rudder, so it is 0), roll = -atan(v w_eff / g) (the paper's course rate is CCW
  positive, a MAVLink roll right-wing-down positive) where w_eff closes the loop on the
  measured course rate. Re-sent by ``stream`` so the 3 s GUIDED_TIMEOUT never lapses while
  engaged. ``turn="heading"``: ``MAV_CMD_GUIDED_CHANGE_HEADING`` (param1 0 = course over
  ground) to the course ``lookahead_s`` ahead with lateral acceleration limit v |w_eff|,
  which is what makes ArduPlane bank atan(a/g).
- climb, ``climb="altitude"`` (default): ``MAV_CMD_GUIDED_CHANGE_ALTITUDE`` (COMMAND_INT,
  MAV_FRAME_GLOBAL = AMSL, param3 = 0) to an altitude the plane can reach within one tick at
  the commanded climb rate. ArduPlane ignores that command's rate (ArduPilot issue 33846) and
  climbs at its TECS limits; a non-zero param3 barely moves it (measured). ``climb="pitch"``:
  a roll+pitch override (type_mask 196), pitch = asin(climb / v) + ``pitch_trim_rad``.
- engagement (``engage``: the loop calls it before the first command of every engagement,
  also after a release, a hand-back or a companion restart): the bank slews from
  the *measured* bank (ATTITUDE roll) to the commanded one at ``companion.engage_bank_rate_deg_s``
  at most (:class:`BankSlew`), so the first command is within rate x tick_s of where the
  aircraft is; once the command is reached, commands pass unchanged. In ``turn="heading"`` the
  slewed bank sets the turn rate and lateral-acceleration limit. The course-rate integral is
  held at zero while the slew limits the bank (the aircraft lags the command by design).
- guided loiter point (the loop calls ``aim_loiter(orbit)`` every commanding tick; the
  command then sends it first, before its own messages, via ``keep_loiter``; a refused
  command sends nothing at all): ``MAV_CMD_DO_REPOSITION`` (COMMAND_INT, param2 = 0: never a mode change) at the
  current orbit's centre and height (clamped to [orbit] h_min_m..h_max_m), radius as the
  hold's for the speed this command sends, counter-clockwise, every
  ``companion.guided_loiter_period_s``, when the orbit moved more than
  ``companion.guided_loiter_move_m`` and when a faster speed needs a wider radius. While commanding nothing changes (in
  GUIDED ArduPlane keeps the roll override, the speed and the altitude targets: Plane::set_mode
  returns at once, set_guided_WP touches no guided_state; it cancels a CHANGE_HEADING target,
  which the same tick's command re-sends); when the companion dies, ArduPlane flies to that
  point after GUIDED_TIMEOUT and circles it. The speed is re-sent after each one (not needed
  by the source; one message). ACKs are checked on the next calls: a refusal or no ACK in
  3 s is logged and counted (``loiter_counts``), never raised. docs/reliability.md.
- hold (hand back): ``MAV_CMD_DO_REPOSITION`` (COMMAND_INT only) at the orbit centre,
  radius r_d less ArduPlane's measured ~16 m overshoot but at least the turn radius of the
  speed it keeps at the envelope's bank (:func:`loiter_radius_m`; the guided loiter point's
  too), counter-clockwise (param4 < 0) like the NMPC's orbits; ArduPlane then loiters there
  on its own in GUIDED.
"""

from __future__ import annotations

import logging
import math

from pymavlink import mavutil

from companion.adapters.base import (
    AckSource,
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
from companion.frames import (
    G_M_S2,
    GeoOrigin,
    course_rate_to_roll,
    course_to_heading_deg,
    roll_to_course_rate,
    wrap_pi_scalar,
)
from companion.params import Params

mav = mavutil.mavlink
log = logging.getLogger(__name__)

TYPE_MASK_ROLL_ONLY = 198  # ignore body rates, throttle; attitude bits -> roll only (ArduPlane)
TYPE_MASK_ROLL_PITCH = 196
TYPE_MASK_PITCH_ONLY = 197
REPOSITION_RADIUS_OVERSHOOT_M = 16.0
REPOSITION_RADIUS_MIN_M = 20.0
LOITER_ACK_TIMEOUT_S = 3.0  # a guided loiter point with no COMMAND_ACK this long: counted
LOITER_RADIUS_GROW_M = 1.0  # the loiter point is re-sent at once when its radius must grow more
# the loiter is never tighter than this x the tightest turn at the envelope's bank (1.2: 45 deg
# at bank_max 50): at the limit itself JSBSim's ArduPlane flew 64 m for 55.8 m asked at 25.5 m/s,
# 14 m off the point (a CI failure of tests/test_fault_mission_loiter.py, session 8)
LOITER_TURN_FACTOR = 1.2


def loiter_radius_m(orbit_radius_m: float, turn_radius_m: float) -> float:
    """The radius handed to ArduPlane's own loiter: the orbit's less the ~16 m real ArduPlane
    flew wide, but never below the tightest turn at the airspeed it keeps
    (``Envelope.turn_radius_m``): ArduPlane's L1 loiter (NAVL1_LIM_BANK 0, the default) takes
    any radius, saturates at ROLL_LIMIT_DEG and circles off the point (measured on the
    emulator, docs/reliability.md). The turn is widened by ``LOITER_TURN_FACTOR``: an
    aircraft asked for a circle at its bank limit has nothing left to correct with."""
    return max(orbit_radius_m - REPOSITION_RADIUS_OVERSHOOT_M, LOITER_TURN_FACTOR * turn_radius_m,
               REPOSITION_RADIUS_MIN_M)


TURNS = ("roll", "heading")
CLIMBS = ("altitude", "pitch")


class ArduPlaneAdapter:
    name = "ardupilot"
    control_mode = "GUIDED"

    def __init__(
        self,
        port: MavlinkPort,
        params: Params,
        origin: GeoOrigin,
        *,
        turn: str = "roll",
        climb: str = "altitude",
        refresh_s: float = 2.0,
        lookahead_s: float = 1.0,
        pitch_trim_rad: float = 0.03,
        altitude_lead_s: float | None = None,
    ) -> None:
        if turn not in TURNS:
            raise ValueError(f"ArduPlane turn method {turn!r} must be one of {TURNS}")
        if climb not in CLIMBS:
            raise ValueError(f"ArduPlane climb method {climb!r} must be one of {CLIMBS}")
        self.port = port
        self.params = params
        self.origin = origin
        self.turn = turn
        self.climb = climb
        self.refresh_s = refresh_s
        self.lookahead_s = lookahead_s
        self.pitch_trim_rad = pitch_trim_rad
        # how far ahead (s of the commanded climb) the GUIDED_CHANGE_ALTITUDE target sits:
        # ArduPlane's TECS filters the height demand (TECS_HDEM_TCONST, 3 s by default); one
        # tick (0.5 s) got 0.13-0.29 of the climb in SITL, 1.5 s was the best compromise
        # measured, 3 s climbed better but flew wider orbits (docs/results.md, SITL)
        if altitude_lead_s is None:  # [companion] ardupilot_altitude_lead_s
            altitude_lead_s = params.companion.ardupilot_altitude_lead_s
        if not (math.isfinite(altitude_lead_s) and altitude_lead_s > 0):
            raise ValueError(f"altitude lead {altitude_lead_s!r} s must be finite and > 0")
        # the altitude target sits climb x lead ahead: TECS climbs at about lead /
        # TECS_HDEM_TCONST of the asked rate (3 s by default; docs/results.md, SITL)
        self.altitude_lead_s = altitude_lead_s
        self.envelope = Envelope(params.envelope)
        self.loop = TurnRateLoop()
        self.slew = BankSlew(math.radians(params.companion.engage_bank_rate_deg_s),
                             params.companion.tick_s)
        self.refused = 0
        self._last_speed: tuple[float, float] | None = None  # value, time
        self._override: tuple[float, float] | None = None  # roll, pitch to re-send
        self._last_override_s = -math.inf
        # the guided loiter point kept on the current orbit (keep_loiter)
        self.loiter_period_s = params.companion.guided_loiter_period_s
        self.loiter_move_m = params.companion.guided_loiter_move_m
        self.loiter_counts = {"sent": 0, "accepted": 0, "refused": 0, "no_ack": 0,
                              "invalid": 0}
        self._acks = port if isinstance(port, AckSource) else None
        # x, y, z, time, radius of the last loiter point sent
        self._loiter_last: tuple[float, float, float, float, float] | None = None
        self._kept_airspeed_m_s: float | None = None  # the speed ArduPlane keeps (last sent)
        self._loiter_pending: tuple[float, tuple[int, float] | None] | None = None
        self._loiter_orbit: Orbit | None = None  # aimed at by the loop for the next command

    def in_control(self, mode: str) -> bool:
        return mode == self.control_mode

    def engage(self, state: VehicleState, now_s: float) -> list[Sent]:
        """Fresh start in GUIDED: every target is re-sent on the next command, and the bank
        slews from the measured one."""
        self.loop.reset()
        self.slew.start()
        self._last_speed = None
        self._kept_airspeed_m_s = None  # a mode change resets ArduPlane's guided targets
        self._override = None
        self._loiter_last = None  # the first commanding tick aims the loiter point at once
        return []

    def release(self) -> None:
        """Stop at once: nothing more is sent (the override lapses in ArduPlane's 3 s)."""
        self._override = None
        self._last_speed = None
        self.loop.reset()
        self.slew.stop()
        self._loiter_last = None
        self._loiter_pending = None
        self._loiter_orbit = None

    def prime(self, state: VehicleState, now_s: float) -> list[Sent]:
        return []  # GUIDED needs no stream before engagement

    def command(self, cmd: GuidanceCommand, state: VehicleState, now_s: float,
                plan_xyz_t: tuple[tuple[float, float, float, float], ...] = ()) -> list[Sent]:
        try:
            Envelope.check(airspeed=cmd.airspeed_m_s, turn_rate=cmd.turn_rate_rad_s,
                           climb=cmd.climb_rate_m_s, state_z=state.z_m,
                           state_v=state.airspeed_m_s, state_chi=state.chi_rad)
            Envelope.check_position(state_z=state.z_m)
        except CommandRefused:
            self.refused += 1
            self._override = None
            raise
        out: list[Sent] = []
        if self._loiter_orbit is not None:  # first: DO_REPOSITION cancels CHANGE_HEADING
            # its radius fits the speed this command sends
            out.extend(self.keep_loiter(self._loiter_orbit, now_s, cmd.airspeed_m_s))
        out.extend(self._speed(cmd.airspeed_m_s, now_s))
        v = max(state.airspeed_m_s, self.params.envelope.airspeed_min_m_s)
        w_eff = self.loop.effective(cmd.turn_rate_rad_s, state.turn_rate_rad_s, now_s)
        clamped: list[str] = []
        roll = self.envelope.bank(course_rate_to_roll(w_eff, v), clamped)
        roll, slewed = self.slew.limit(roll, state.bank_rad, now_s)
        if slewed:
            clamped.append("bank_slew")  # in the tick log's "clamped" of what is sent
            self.loop.reset()  # no wind-up while the aircraft lags the slewed bank on purpose
            roll = self.envelope.bank(roll, clamped)  # the measured bank may be beyond it
        climb = self.envelope.climb(plan_climb_rate(cmd, plan_xyz_t), clamped)
        pitch: float | None = None
        if self.climb == "pitch":
            pitch = self.envelope.pitch(math.asin(max(-1.0, min(1.0, climb / v)))
                                        + self.pitch_trim_rad, v, clamped)
        if self.turn == "roll":
            self._override = (roll, pitch if pitch is not None else 0.0)
            out.append(self._send_override(now_s, clamped, state.bank_rad))
        else:
            w_lim = roll_to_course_rate(roll, v)  # the turn rate the clamped bank allows
            chi_t = wrap_pi_scalar(state.chi_rad + w_lim * self.lookahead_s)
            accel = self.envelope.lateral_accel(max(abs(v * w_lim), 0.5), clamped)
            hdg = course_to_heading_deg(chi_t)
            self.port.command_int(mav.MAV_CMD_GUIDED_CHANGE_HEADING, mav.MAV_FRAME_GLOBAL,
                                  0.0, hdg, accel)
            out.append(Sent("change_heading", {"heading_deg": hdg, "lateral_accel_m_s2": accel,
                                               "bank_rad": math.copysign(
                                                   math.atan(accel / G_M_S2), -w_lim)},
                            tuple(clamped)))
            if pitch is not None:
                self._override = (0.0, pitch)
                out.append(self._send_override(now_s, clamped))
        if self.climb == "altitude":
            target_z = state.z_m + climb * self.altitude_lead_s
            alt_amsl = self.origin.alt_m + target_z
            self.port.command_int(mav.MAV_CMD_GUIDED_CHANGE_ALTITUDE, mav.MAV_FRAME_GLOBAL,
                                  0.0, 0.0, 0.0, 0.0, 0, 0, alt_amsl)
            out.append(Sent("change_altitude", {"alt_amsl_m": alt_amsl, "target_z_m": target_z,
                                                "climb_m_s": climb}, tuple(clamped)))
        return out

    def _speed(self, v_cmd: float, now_s: float) -> list[Sent]:
        clamped: list[str] = []
        v = self.envelope.airspeed(v_cmd, clamped)
        last = self._last_speed
        if last is not None and abs(last[0] - v) <= 0.25 and now_s - last[1] < self.refresh_s:
            return []
        self.port.command_int(mav.MAV_CMD_GUIDED_CHANGE_SPEED, mav.MAV_FRAME_GLOBAL,
                              float(mav.SPEED_TYPE_AIRSPEED), v, 0.0)
        self._last_speed = (v, now_s)
        self._kept_airspeed_m_s = v
        return [Sent("change_speed", {"airspeed_m_s": v}, tuple(clamped))]

    def _send_override(self, now_s: float, clamped: list[str],
                       measured_bank_rad: float | None = None) -> Sent:
        assert self._override is not None
        roll, pitch = self._override
        if self.climb != "pitch":
            mask = TYPE_MASK_ROLL_ONLY
        elif self.turn == "roll":
            mask = TYPE_MASK_ROLL_PITCH
        else:
            mask = TYPE_MASK_PITCH_ONLY
        self.port.set_attitude_target(mask, euler_to_quaternion(roll, pitch, 0.0))
        self._last_override_s = now_s
        values = {"roll_rad": roll, "pitch_rad": pitch, "type_mask": float(mask)}
        if measured_bank_rad is not None:  # for the log: the command against the aircraft's bank
            values["bank_measured_rad"] = measured_bank_rad
        return Sent("attitude_override", values, tuple(clamped))

    def stream(self, state: VehicleState | None, now_s: float) -> list[Sent]:
        """Keep the roll override alive between ticks (ArduPlane drops it after 3 s)."""
        if self._override is None or now_s - self._last_override_s < 1.0:
            return []
        return [self._send_override(now_s, [])]

    def aim_loiter(self, orbit: Orbit | None) -> None:
        """The orbit the next command keeps ArduPlane's loiter point on (None: none)."""
        self._loiter_orbit = orbit

    def circle_radius_m(self, orbit: Orbit) -> float:
        """The radius ArduPlane's own loiter of ``orbit`` gets, at the speed last sent."""
        return self._hold_radius_m(orbit, None)

    def _hold_radius_m(self, orbit: Orbit, airspeed_m_s: float | None) -> float:
        if airspeed_m_s is None or not math.isfinite(airspeed_m_s):
            airspeed_m_s = self._kept_airspeed_m_s
        if airspeed_m_s is None:
            airspeed_m_s = self.params.uav.v0_m_s  # ArduPlane's cruise, near enough
        return loiter_radius_m(orbit.radius_m, self.envelope.turn_radius_m(airspeed_m_s))

    def keep_loiter(self, orbit: Orbit, now_s: float,
                    airspeed_m_s: float | None = None) -> list[Sent]:
        """While commanding: ArduPlane's own GUIDED loiter point follows the current orbit
        (DO_REPOSITION without the mode-change flag), so a dead companion leaves the aircraft
        circling the last orbit after GUIDED_TIMEOUT, at a radius it can turn at the speed it
        keeps (``airspeed_m_s``; None: the last one sent, else v0; :func:`loiter_radius_m`).
        Re-sent on the period, when the orbit moved, and at once when a faster speed needs a
        wider circle. Never raises: a bad orbit is counted (``invalid``) and nothing is
        sent."""
        if self.loiter_period_s <= 0.0:
            return []
        self._check_loiter_ack(now_s)
        radius = self._hold_radius_m(orbit, airspeed_m_s)
        last = self._loiter_last
        if last is not None and math.isfinite(now_s):
            moved = math.hypot(orbit.centre_x_m - last[0], orbit.centre_y_m - last[1])
            moved = max(moved, abs(orbit.height_m - last[2]))
            if now_s - last[3] < self.loiter_period_s and not (
                    self.loiter_move_m > 0.0 and moved > self.loiter_move_m) and not (
                    radius > last[4] + LOITER_RADIUS_GROW_M):
                return []
        clamped: list[str] = []
        try:
            if not math.isfinite(now_s):
                raise CommandRefused(f"loop time {now_s!r} is not finite: nothing sent")
            z = self.envelope.height(orbit.height_m, self.params.orbit, clamped)
            lat, lon, alt_m = hold_target(self.origin, Orbit(orbit.centre_x_m, orbit.centre_y_m,
                                                             z, orbit.radius_m))
        except CommandRefused as exc:
            self.loiter_counts["invalid"] += 1
            if self.loiter_counts["invalid"] == 1:
                log.warning("guided loiter point not sent: %s (further ones only counted)", exc)
            return []
        before = self._ack_key()
        self.port.command_int(mav.MAV_CMD_DO_REPOSITION, mav.MAV_FRAME_GLOBAL,
                              -1.0, 0.0, radius, -1.0, lat, lon, alt_m)
        self.loiter_counts["sent"] += 1
        self._loiter_last = (orbit.centre_x_m, orbit.centre_y_m, orbit.height_m, now_s, radius)
        if self._acks is not None and self._loiter_pending is None:
            self._loiter_pending = (now_s, before)  # else the oldest unanswered one's clock runs
        self._last_speed = None  # re-sent by this tick's command (defensive; ArduPlane keeps it)
        return [Sent("guided_loiter", {"lat_e7": float(lat), "lon_e7": float(lon),
                                       "alt_amsl_m": alt_m, "radius_m": radius},
                     tuple(clamped))]

    def _ack_key(self) -> tuple[int, float] | None:
        a = self._acks.ack(mav.MAV_CMD_DO_REPOSITION) if self._acks is not None else None
        return None if a is None else (int(a.result), float(a.stamp_s))

    def _check_loiter_ack(self, now_s: float) -> None:
        """The last guided loiter point's COMMAND_ACK: refusals and silence are counted and
        logged (the first, then every 20th), never raised."""
        if self._loiter_pending is None:
            return
        sent_s, before = self._loiter_pending
        key = self._ack_key()
        if key is not None and key != before:
            self._loiter_pending = None
            if key[0] == mav.MAV_RESULT_ACCEPTED:
                self.loiter_counts["accepted"] += 1
                return
            self.loiter_counts["refused"] += 1
            if self.loiter_counts["refused"] % 20 == 1:
                log.warning("ArduPlane refused the guided loiter point (DO_REPOSITION result "
                            "%d, %d refused so far): a dead companion would leave it at the "
                            "previous one", key[0], self.loiter_counts["refused"])
        elif not (now_s - sent_s <= LOITER_ACK_TIMEOUT_S):
            self._loiter_pending = None
            self.loiter_counts["no_ack"] += 1
            if self.loiter_counts["no_ack"] % 20 == 1:
                log.warning("no COMMAND_ACK for the guided loiter point within %.0f s "
                            "(%d so far)", LOITER_ACK_TIMEOUT_S, self.loiter_counts["no_ack"])

    def hold(self, orbit: Orbit, state: VehicleState | None, now_s: float) -> list[Sent]:
        """Hand back: ArduPlane loiters at the last orbit centre by itself (DO_REPOSITION),
        at a radius it can turn at the speed last sent (it keeps it; :func:`loiter_radius_m`)."""
        self.release()
        lat, lon, alt_m = hold_target(self.origin, orbit)
        radius = self._hold_radius_m(orbit, None)
        self.port.command_int(mav.MAV_CMD_DO_REPOSITION, mav.MAV_FRAME_GLOBAL,
                              -1.0, float(mav.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE), radius, -1.0,
                              lat, lon, alt_m)
        return [Sent("reposition", {"lat_e7": float(lat), "lon_e7": float(lon),
                                    "alt_amsl_m": alt_m, "radius_m": radius})]
