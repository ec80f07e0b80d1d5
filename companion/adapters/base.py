"""The adapter protocol, the port adapters send through, and the last-step envelope clamp.

Every number that leaves the companion for an autopilot passes :class:`Envelope` first,
whatever produced it (NMPC, LVFG, a hold, a bug): airspeed within
[airspeed_min, airspeed_max], bank within +-bank_max, climb within [-sink_max, climb_max],
pitch within +-asin(climb_max / v). A non-finite input is never sent: the adapter sends
nothing that tick and counts it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

from companion.datatypes import GuidanceCommand, Orbit, VehicleState
from companion.frames import GeoOrigin, bank_to_turn_rate
from companion.params import EnvelopeParams, OrbitParams


class MavlinkPort(Protocol):
    """What adapters need of :class:`companion.mavlink_link.MavlinkLink` (tests may fake it)."""

    def command_int(self, command: int, frame: int, p1: float = 0.0, p2: float = 0.0,
                    p3: float = 0.0, p4: float = 0.0, x: int = 0, y: int = 0,
                    z: float = 0.0) -> bool: ...

    def command_long(self, command: int, *params: float) -> bool: ...

    def set_attitude_target(self, type_mask: int, q: tuple[float, float, float, float],
                            thrust: float = 0.0) -> bool: ...

    def set_position_target_global_int(self, type_mask: int, lat_e7: int, lon_e7: int,
                                       alt_m: float,
                                       vel_ned: tuple[float, float, float]) -> bool: ...


@dataclass(slots=True)
class Sent:
    """What an adapter sent for one command (for the tick log and the tests)."""

    kind: str
    values: dict[str, float] = field(default_factory=dict)
    clamped: tuple[str, ...] = ()


class Adapter(Protocol):
    """Turns a guidance command into what one autopilot accepts."""

    name: str
    control_mode: str  # the mode in which the companion may command ("GUIDED", "OFFBOARD")

    def in_control(self, mode: str) -> bool: ...

    def engage(self, state: VehicleState, now_s: float) -> list[Sent]: ...

    def command(self, cmd: GuidanceCommand, state: VehicleState, now_s: float,
                plan_xyz_t: tuple[tuple[float, float, float, float], ...] = ()) -> list[Sent]: ...

    def stream(self, state: VehicleState | None, now_s: float) -> list[Sent]: ...

    def prime(self, state: VehicleState, now_s: float) -> list[Sent]: ...

    def hold(self, orbit: Orbit, state: VehicleState | None, now_s: float) -> list[Sent]: ...

    def release(self) -> None: ...


class AckLike(Protocol):
    @property
    def result(self) -> int: ...

    @property
    def stamp_s(self) -> float: ...


@runtime_checkable
class AckSource(Protocol):
    """The latest COMMAND_ACK per command (``MavlinkLink.ack``); a port without it gets no
    ACK checks."""

    def ack(self, command: int) -> AckLike | None: ...


@runtime_checkable
class KeepsLoiter(Protocol):
    """An adapter that keeps the autopilot's own loiter point on the current orbit while
    commanding (ArduPlane GUIDED), so a dead companion leaves the aircraft circling there:
    ``aim_loiter`` before ``command``, which sends it (first) when due."""

    def aim_loiter(self, orbit: Orbit | None) -> None: ...

    def circle_radius_m(self, orbit: Orbit) -> float:
        """The radius the autopilot is told to circle ``orbit`` at (at the speed last sent)."""
        ...


MAX_POSITION_M = 1e6  # a position or altitude this far from the origin is never sent


class CommandRefused(ValueError):
    """A command had a non-finite field; nothing was sent."""


@dataclass(slots=True)
class Envelope:
    p: EnvelopeParams
    clamp_counts: dict[str, int] = field(default_factory=dict)

    def _count(self, what: str) -> None:
        self.clamp_counts[what] = self.clamp_counts.get(what, 0) + 1

    @staticmethod
    def check(**vals: float) -> None:
        bad = [k for k, v in vals.items() if not math.isfinite(v)]
        if bad:
            raise CommandRefused(f"non-finite {', '.join(bad)}: nothing sent")

    @staticmethod
    def check_position(**vals: float) -> None:
        """Positions/altitudes sent must be finite and within MAX_POSITION_M of the origin."""
        Envelope.check(**vals)
        far = [k for k, v in vals.items() if abs(v) > MAX_POSITION_M]
        if far:
            raise CommandRefused(f"{', '.join(far)} beyond {MAX_POSITION_M:.0f} m: nothing sent")

    def airspeed(self, v: float, clamped: list[str]) -> float:
        self.check(airspeed=v)
        out = min(max(v, self.p.airspeed_min_m_s), self.p.airspeed_max_m_s)
        if out != v:
            clamped.append("airspeed")
            self._count("airspeed")
        return out

    def bank(self, phi_rad: float, clamped: list[str]) -> float:
        self.check(bank=phi_rad)
        lim = math.radians(self.p.bank_max_deg)
        out = min(max(phi_rad, -lim), lim)
        if out != phi_rad:
            clamped.append("bank")
            self._count("bank")
        return out

    def climb(self, w_m_s: float, clamped: list[str]) -> float:
        self.check(climb=w_m_s)
        out = min(max(w_m_s, -self.p.sink_max_m_s), self.p.climb_max_m_s)
        if out != w_m_s:
            clamped.append("climb")
            self._count("climb")
        return out

    def pitch(self, theta_rad: float, speed_m_s: float, clamped: list[str]) -> float:
        self.check(pitch=theta_rad)
        v = max(speed_m_s, self.p.airspeed_min_m_s)
        up = math.asin(min(1.0, self.p.climb_max_m_s / v))
        down = math.asin(min(1.0, self.p.sink_max_m_s / v))
        out = min(max(theta_rad, -down), up)
        if out != theta_rad:
            clamped.append("pitch")
            self._count("pitch")
        return out

    def height(self, z_m: float, orbit: OrbitParams, clamped: list[str]) -> float:
        """A loiter height handed to the autopilot: within [h_min_m, h_max_m] of [orbit]."""
        self.check(height=z_m)
        out = min(max(z_m, orbit.h_min_m), orbit.h_max_m)
        if out != z_m:
            clamped.append("height")
            self._count("height")
        return out

    def turn_radius_m(self, airspeed_m_s: float) -> float:
        """The tightest circle at this airspeed (clamped to the envelope's) and the envelope's
        bank: v^2 / (g tan bank_max)."""
        v = min(max(airspeed_m_s, self.p.airspeed_min_m_s), self.p.airspeed_max_m_s)
        return v / bank_to_turn_rate(math.radians(self.p.bank_max_deg), v)

    def lateral_accel(self, a_m_s2: float, clamped: list[str]) -> float:
        self.check(lateral_accel=a_m_s2)
        lim = 9.80665 * math.tan(math.radians(self.p.bank_max_deg))
        out = min(max(a_m_s2, 0.0), lim)
        if out != a_m_s2:
            clamped.append("lateral_accel")
            self._count("lateral_accel")
        return out


def hold_target(origin: GeoOrigin, orbit: Orbit) -> tuple[int, int, float]:
    """The hand-back loiter point of an orbit as MAVLink (lat 1e7, lon 1e7, alt AMSL m),
    after the same finiteness and range checks as every other position sent."""
    vals = (orbit.centre_x_m, orbit.centre_y_m, orbit.height_m, orbit.radius_m)
    if not all(math.isfinite(v) for v in vals):
        raise CommandRefused(f"hold orbit {vals} is not finite: nothing sent")
    Envelope.check_position(x=orbit.centre_x_m, y=orbit.centre_y_m, z=orbit.height_m,
                            r=orbit.radius_m)
    lat, lon, alt_mm = origin.enu_to_mavlink((orbit.centre_x_m, orbit.centre_y_m, orbit.height_m))
    return lat, lon, alt_mm / 1000.0


def euler_to_quaternion(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """ZYX Euler (rad) -> quaternion (w, x, y, z), as MAVLink's q field wants."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def quaternion_to_euler(q: tuple[float, float, float, float]) -> tuple[float, float, float]:
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


class TurnRateLoop:
    """Closes the loop on measured course rate: the autopilots turn at 0.7-0.9 of
    g tan(phi)/V (design.md, measured), so a pure feed-forward bank turns too wide.
    w_eff = w_cmd + ki * integral(w_cmd - w_meas), the integral clamped to +-max_trim.

    Each call integrates the interval since the one before against the command that stood
    over it (the previous call's ``w_cmd``), not the one just given: a new command's error
    is integrated from its own arrival on (charging it over the tick before opened every
    turn-rate step with ~30 % extra command). An interval ending in a non-finite measured
    rate is skipped (nothing integrated; the new command stands from then); a non-finite time
    or command restarts the loop's interval (the next call integrates nothing)."""

    def __init__(self, ki: float = 0.6, max_trim_rad_s: float = 0.15) -> None:
        self.ki = ki
        self.max_trim = max_trim_rad_s
        self._integ = 0.0
        self._last_s: float | None = None
        self._standing = 0.0  # the command given at _last_s, standing since

    def reset(self) -> None:
        self._integ = 0.0
        self._last_s = None
        self._standing = 0.0

    def effective(self, w_cmd: float, w_meas: float, now_s: float) -> float:
        if not (math.isfinite(now_s) and math.isfinite(w_cmd)):
            self._last_s = None  # nothing to time or stand: the next call starts an interval
            return w_cmd + self.ki * self._integ
        if (math.isfinite(w_meas) and self._last_s is not None
                and 0.0 < now_s - self._last_s <= 2.0):
            dt = now_s - self._last_s
            self._integ += (self._standing - w_meas) * dt
            lim = self.max_trim / max(self.ki, 1e-9)
            self._integ = min(max(self._integ, -lim), lim)
        self._last_s = now_s  # a bad measurement never poisons the integral: interval skipped
        self._standing = w_cmd
        return w_cmd + self.ki * self._integ


class BankSlew:
    """After an engagement, the bank sent slews from the aircraft's *measured* bank to the
    commanded one at ``rate_rad_s`` at most, so the first commands of a fresh (or restarted)
    companion continue from where the aircraft is instead of stepping to a new bank.

    The rule (``limit``): the first command after :meth:`start` is within ``rate * tick_s`` of
    the measured bank (``tick_s``: the loop period, the time one command stands); each later
    one within ``rate * dt`` of the one before (dt: the time since it, capped at ``tick_s``).
    Once a command reaches its target inside that step, slewing ends and commands pass
    unchanged until the next :meth:`start`. A non-finite measured bank is taken as level (0):
    the first command then is at most ``rate * tick_s`` from level."""

    def __init__(self, rate_rad_s: float, tick_s: float) -> None:
        if not (math.isfinite(rate_rad_s) and rate_rad_s > 0 and math.isfinite(tick_s)
                and tick_s > 0):
            raise ValueError(f"bank slew rate {rate_rad_s!r} rad/s and tick {tick_s!r} s must "
                             "be finite and > 0")
        self.rate_rad_s = rate_rad_s
        self.tick_s = tick_s
        self.active = False
        self._prev: tuple[float, float] | None = None  # bank sent, time

    def start(self) -> None:
        """An engagement: the next command slews from the measured bank."""
        self.active = True
        self._prev = None

    def stop(self) -> None:
        self.active = False
        self._prev = None

    def limit(self, target_rad: float, measured_rad: float, now_s: float) -> tuple[float, bool]:
        """(bank to send, whether the slew limited it). ``target_rad`` must be finite."""
        if not self.active:
            return target_rad, False
        if self._prev is None:
            prev, dt = (measured_rad if math.isfinite(measured_rad) else 0.0), self.tick_s
        else:
            prev, t = self._prev
            dt = min(max(now_s - t, 0.0), self.tick_s) if math.isfinite(now_s) else 0.0
        step = self.rate_rad_s * dt
        out = prev + min(max(target_rad - prev, -step), step)
        limited = out != target_rad
        if limited:
            self._prev = (out, now_s)
        else:
            self.stop()
        return out, limited


def plan_climb_rate(cmd: GuidanceCommand,
                    plan_xyz_t: tuple[tuple[float, float, float, float], ...]) -> float:
    """The vertical speed to ask of the autopilot: the plan's mean over its horizon when a
    plan is given (its first step barely differs from the current path angle, because of
    the model's path-angle lag, so a one-step climb rate would never leave level flight),
    else the command's own climb rate."""
    if len(plan_xyz_t) >= 2:
        (t0, _, _, z0), (t1, _, _, z1) = plan_xyz_t[0], plan_xyz_t[-1]
        if t1 - t0 > 1e-6 and math.isfinite(z1 - z0):
            return (z1 - z0) / (t1 - t0)
    return cmd.climb_rate_m_s
