"""Step responses of the PX4 path, ``relay-sim characterise --personality px4``: the emulated
PX4 (JSBSim + ``sim.autopilot.px4``) in OFFBOARD, driven by the companion's real
:class:`companion.adapters.px4.Px4Adapter` (method "attitude": SET_ATTITUDE_TARGET with thrust
at its stream rate; the adapter's own turn-rate, trim-pitch, height and speed loops) given
:class:`GuidanceCommand` steps at the companion's tick, as ``companion/loop.py`` drives it.

Everything runs in-process in simulator time (60 Hz), with no sockets, but through MAVLink:
what the adapter sends is encoded, parsed and handled by the emulator as a message off the
wire would be (``sim.mavlink_endpoint.Telemetry.handle``), and the emulator's telemetry
streams (at the rates the companion asks for) are encoded, parsed and decoded by the
companion's :class:`TelemetryDecoder` into the ``VehicleState`` the adapter sees. The step
figures are measured on the simulator's truth, as for ArduPlane.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav

from companion.adapters.px4 import Px4Adapter
from companion.datatypes import GuidanceCommand, VehicleState
from companion.mavlink_link import COMPANION_COMPONENT, STREAM_RATES_HZ
from companion.mavlink_telemetry import TelemetryDecoder
from companion.params import Params
from sim.autopilot.core import Vehicle, VehicleConfig
from sim.commands.characterise_cmd import DT_S, Step, check_inputs, fit_step, report
from sim.fdm import FdmState, G, Wind
from sim.mavlink_endpoint import Telemetry

PX4_OFFBOARD_MAIN = 6


class _Sink:
    """A file for pymavlink's encoder: each packed message goes to ``deliver``."""

    def __init__(self, deliver: Callable[[bytes], None]) -> None:
        self.deliver = deliver

    def write(self, buf: bytes) -> None:
        self.deliver(bytes(buf))


class _VehicleSide:
    """The emulator's endpoint stand-in: ``send(name, **fields)`` as MavlinkEndpoint's, the
    packed bytes parsed on the companion side and decoded by its TelemetryDecoder."""

    def __init__(self, sysid: int, decoder: TelemetryDecoder) -> None:
        self.decoder = decoder
        self.parser = mav.MAVLink(None)
        self.mav = mav.MAVLink(_Sink(self._deliver), srcSystem=sysid, srcComponent=1)
        self.bad_count = 0
        self.rx_count = 0

    def _deliver(self, buf: bytes) -> None:
        for m in self.parser.parse_buffer(buf) or []:
            self.decoder.handle(m)

    def send(self, name: str, **fields: Any) -> None:
        self.mav.send(getattr(self.mav, f"{name.lower()}_encode")(**fields))


class InProcessPort:
    """The companion's :class:`MavlinkPort` (encoded as ``MavlinkLink`` encodes), delivering
    each message to the emulator's message handler in the same process."""

    def __init__(self, telemetry: Telemetry, sysid: int, clock: Callable[[], float]) -> None:
        self.telemetry = telemetry
        self.sysid = sysid
        self.clock = clock
        self.parser = mav.MAVLink(None)
        self.mav = mav.MAVLink(_Sink(self._deliver), srcSystem=sysid,
                               srcComponent=COMPANION_COMPONENT)
        self.sent: dict[str, int] = {}

    def _deliver(self, buf: bytes) -> None:
        for m in self.parser.parse_buffer(buf) or []:
            self.sent[m.get_type()] = self.sent.get(m.get_type(), 0) + 1
            self.telemetry.handle(m)

    def _boot_ms(self) -> int:
        return int(self.clock() * 1000.0) & 0xFFFFFFFF

    def command_int(self, command: int, frame: int, p1: float = 0.0, p2: float = 0.0,
                    p3: float = 0.0, p4: float = 0.0, x: int = 0, y: int = 0,
                    z: float = 0.0) -> bool:
        self.mav.send(self.mav.command_int_encode(self.sysid, 1, frame, command, 0, 0, p1, p2,
                                                  p3, p4, x, y, z))
        return True

    def command_long(self, command: int, *params: float) -> bool:
        p = [*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
        self.mav.send(self.mav.command_long_encode(self.sysid, 1, command, 0, *p))
        return True

    def set_attitude_target(self, type_mask: int, q: tuple[float, float, float, float],
                            thrust: float = 0.0) -> bool:
        self.mav.send(self.mav.set_attitude_target_encode(self._boot_ms(), self.sysid, 1,
                                                          type_mask, list(q), 0.0, 0.0, 0.0,
                                                          thrust))
        return True

    def set_position_target_global_int(self, type_mask: int, lat_e7: int, lon_e7: int,
                                       alt_m: float,
                                       vel_ned: tuple[float, float, float]) -> bool:
        self.mav.send(self.mav.set_position_target_global_int_encode(
            self._boot_ms(), self.sysid, 1, mav.MAV_FRAME_GLOBAL_INT, type_mask, lat_e7, lon_e7,
            alt_m, *vel_ned, 0, 0, 0, 0, 0))
        return True


class Px4Rig:
    """One emulated PX4 fixed-wing, flown in OFFBOARD by the companion's PX4 adapter."""

    def __init__(self, params: Params, airspeed_m_s: float, alt_m: float, wind: Wind,
                 stream_hz: float) -> None:
        cfg = VehicleConfig(personality="px4", udp_port=-1, tcp_port=-1, start="air",
                            boot_delay_s=0.0, start_airspeed_m_s=airspeed_m_s,
                            start_alt_m=alt_m, wind=wind)
        from sim.world import make_personality

        self.v = Vehicle(cfg, make_personality("px4"))
        self.t = 0.0
        self.decoder = TelemetryDecoder(origin=self.v.origin, target_system=None,
                                        now=lambda: self.t)
        self.telemetry = Telemetry(self.v, _VehicleSide(cfg.system_id, self.decoder),  # type: ignore[arg-type]
                                   epoch_unix_s=0.0)
        self.port = InProcessPort(self.telemetry, cfg.system_id, lambda: self.t)
        self.adapter = Px4Adapter(self.port, params, self.v.origin, method="attitude",
                                  stream_hz=stream_hz)
        self.tick_s = params.companion.tick_s
        self.max_age_s = params.companion.mavlink_timeout_s
        self.cmd = GuidanceCommand(airspeed_m_s, 0.0, 0.0, 0.0)
        self._next_tick_s = 0.0
        self._engaged = False
        self._prev: FdmState | None = None
        self.course_rate_enu = 0.0  # rad/s, counter-clockwise positive (the companion's sense)
        self.telemetry.tick(0.0)
        for msg_id, hz in STREAM_RATES_HZ.items():  # as MavlinkLink.request_streams
            self.port.command_long(mav.MAV_CMD_SET_MESSAGE_INTERVAL, float(msg_id), 1e6 / hz)

    def state(self) -> VehicleState | None:
        return self.decoder.state(max_age_s=self.max_age_s)

    def _companion(self) -> None:
        """What the companion's loop does at this instant: prime while waiting, engage on
        OFFBOARD, then a command every tick and the setpoint stream in between."""
        s = self.state()
        if s is None:
            return
        if not self.adapter.in_control(s.mode):
            if self._engaged:
                raise RuntimeError(f"the PX4 left OFFBOARD (now {s.mode}) during the "
                                   f"characterisation at t = {self.t:.1f} s")
            self.adapter.prime(s, self.t)
            return
        if not self._engaged:
            self._engaged = True
            self.adapter.engage(s, self.t)
            self._next_tick_s = self.t
        if self.t >= self._next_tick_s - 1e-9:
            self._next_tick_s += self.tick_s
            self.adapter.command(self.cmd, s, self.t)
        else:
            self.adapter.stream(s, self.t)

    def step(self, n: int = 1) -> None:
        for _ in range(n):
            self._companion()
            self.t += DT_S
            self.v.step(self.t, DT_S)
            self.telemetry.tick(self.t)
            st = self.v.state()
            if self._prev is not None:
                d = -math.remainder(st.course_rad - self._prev.course_rad, 2 * math.pi)
                self.course_rate_enu += (d / DT_S - self.course_rate_enu) * min(1.0, DT_S / 0.05)
            self._prev = st

    def engage_offboard(self, timeout_s: float = 10.0) -> None:
        """Prime the stream, then switch to OFFBOARD as the operator would (DO_SET_MODE 1 6)."""
        self.step(int(1.0 / DT_S))
        self.port.command_long(mav.MAV_CMD_DO_SET_MODE,
                               float(mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED),
                               float(PX4_OFFBOARD_MAIN), 0.0)
        end = self.t + timeout_s
        while self.t < end and not self._engaged:
            self.step()
        if not self._engaged:
            raise RuntimeError(f"the emulated PX4 did not enter OFFBOARD in {timeout_s:g} s "
                               f"(mode {self.decoder.mode or 'unknown'})")

    def fly(self, cmd: GuidanceCommand, seconds: float,
            signals: dict[str, Callable[[], float]] | None = None,
            ) -> tuple[list[float], dict[str, list[float]]]:
        """Command ``cmd`` (from the next companion tick on) for ``seconds``, recording."""
        self.cmd = cmd
        self._next_tick_s = self.t  # a new command goes out at once, as a fresh solve would
        t0 = self.t
        ts: list[float] = []
        ys: dict[str, list[float]] = {k: [] for k in signals or {}}
        for _ in range(int(round(seconds / DT_S))):
            self.step()
            ts.append(self.t - t0)
            for k, f in (signals or {}).items():
                ys[k].append(f())
        return ts, ys


def characterise_px4(params: Params, airspeed_m_s: float = 20.0, speed_step_m_s: float = 4.0,
                     turn_rate_rad_s: float = 0.3, climb_step_m: float = 60.0,
                     alt_m: float = 120.0, wind: Wind | None = None,
                     stream_hz: float = 10.0) -> dict[str, Any]:
    """Speed, turn-rate (+ roll) and climb steps of the PX4 path; the same figures and JSON
    layout as :func:`sim.commands.characterise_cmd.characterise`."""
    check_inputs(airspeed_m_s, speed_step_m_s, turn_rate_rad_s, climb_step_m)
    rig = Px4Rig(params, airspeed_m_s, alt_m, wind or Wind(), stream_hz)
    v = rig.v
    level = GuidanceCommand(airspeed_m_s, 0.0, 0.0, 0.0)
    rig.engage_offboard()
    rig.fly(level, 15.0)
    steps: dict[str, Step] = {}

    target = airspeed_m_s + speed_step_m_s
    ts, ys = rig.fly(GuidanceCommand(target, 0.0, 0.0, 0.0), 14.0,
                     {"v": lambda: v.state().airspeed_m_s})
    steps["speed"] = fit_step("speed", "m/s", ts, ys["v"], target)
    rig.fly(level, 14.0)

    # turn rate, counter-clockwise positive (left wing down), and the roll that flies it
    bank = -math.atan(airspeed_m_s * turn_rate_rad_s / G)
    lim = math.radians(params.envelope.bank_max_deg)
    bank_cmd = max(-lim, min(lim, bank))
    ts, ys = rig.fly(GuidanceCommand(airspeed_m_s, turn_rate_rad_s, 0.0, 0.0), 8.0,
                     {"w": lambda: rig.course_rate_enu, "roll": lambda: v.state().roll_rad})
    steps["turn_rate"] = fit_step("turn_rate", "rad/s", ts, ys["w"], turn_rate_rad_s)
    steps["roll"] = fit_step("roll", "rad", ts, ys["roll"], bank_cmd)
    rig.fly(level, 12.0)

    climb = params.envelope.climb_max_m_s
    window = min(climb_step_m / climb * 0.8, 12.0)
    ts, ys = rig.fly(GuidanceCommand(airspeed_m_s, 0.0, 0.0, climb), window,
                     {"climb": lambda: v.state().climb_m_s})
    steps["climb"] = fit_step("climb", "m/s", ts, ys["climb"], climb)

    return report("px4", steps, {
        "airspeed_m_s": airspeed_m_s, "speed_step_m_s": speed_step_m_s,
        "turn_rate_rad_s": turn_rate_rad_s, "bank_cmd_deg": math.degrees(bank_cmd),
        "bank_limited": abs(bank_cmd) < abs(bank) - 1e-9,
        "climb_step_m": climb_step_m, "climb_rate_cmd_m_s": climb, "alt_m": alt_m,
        "wind": asdict(wind or Wind()), "aircraft": v.fdm.aircraft,
        "personality": f"px4 OFFBOARD, companion Px4Adapter attitude at {stream_hz:g} Hz, "
                       f"commands every {params.companion.tick_s:g} s",
        "adapter_refused": rig.adapter.refused,
        "messages_to_vehicle": dict(rig.port.sent)})
