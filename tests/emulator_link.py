"""Test helper (not a test module): a pymavlink client stepping a sim World in lockstep.

The world is stepped in the test's own thread, so simulator time only moves inside
``pump``; messages sent by the client reach the emulator's socket before the next tick.
"""

from __future__ import annotations

import math
from typing import Any

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav

from sim.world import World


class Link:
    def __init__(self, world: World, index: int = 0, tcp: bool = False) -> None:
        self.w = world
        sv = world.vehicles[index]
        self.sysid = sv.sysid
        url = f"tcp:127.0.0.1:{sv.tcp_port}" if tcp else f"udpout:127.0.0.1:{sv.udp_port}"
        self.c = mavutil.mavlink_connection(url, source_system=255, source_component=191,
                                            dialect="ardupilotmega")
        self.mav = self.c.mav
        self.log: list[Any] = []
        self.mav.heartbeat_send(mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def close(self) -> None:
        self.c.close()

    def drain(self) -> list[Any]:
        out = []
        while True:
            m = self.c.recv_match(blocking=False)
            if m is None:
                return out
            if m.get_srcSystem() == self.sysid:
                out.append(m)

    def pump(self, sim_s: float) -> list[Any]:
        got: list[Any] = []
        end = self.w.t_s + sim_s - 1e-9
        while self.w.t_s < end:
            self.w.step()
            got += self.drain()
        self.log += got
        return got

    def last(self, kind: str, msgs: list[Any] | None = None) -> Any:
        for m in reversed(self.log if msgs is None else msgs):
            if m.get_type() == kind:
                return m
        return None

    def pump_until(self, pred: Any, timeout_s: float) -> bool:
        end = self.w.t_s + timeout_s
        while self.w.t_s < end:
            self.pump(0.1)
            if pred():
                return True
        return False

    # --- commands -----------------------------------------------------------------------------
    def _ack(self, command: int, timeout_s: float = 0.5) -> int | None:
        end = self.w.t_s + timeout_s
        while self.w.t_s < end:
            for m in self.pump(1 / 60):
                if m.get_type() == "COMMAND_ACK" and m.command == command:
                    return int(m.result)
        return None

    def long(self, command: int, *p: float) -> int | None:
        ps = [*p, 0, 0, 0, 0, 0, 0, 0][:7]
        self.mav.command_long_send(self.sysid, 1, command, 0, *ps)
        return self._ack(command)

    def int_(self, command: int, p1: float = 0, p2: float = 0, p3: float = 0, p4: float = 0,
             x: int = 0, y: int = 0, z: float = 0.0,
             frame: int = mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT) -> int | None:
        self.mav.command_int_send(self.sysid, 1, frame, command, 0, 0, p1, p2, p3, p4, x, y, z)
        return self._ack(command)

    def set_mode(self, mode: int) -> int | None:
        return self.long(mav.MAV_CMD_DO_SET_MODE, 1, mode)

    def attitude(self, roll_deg: float, pitch_deg: float = 0.0, type_mask: int = 198,
                 thrust: float = 0.0, yaw_deg: float = 0.0) -> None:
        r, p, y = (math.radians(a) / 2 for a in (roll_deg, pitch_deg, yaw_deg))
        q = [math.cos(r) * math.cos(p) * math.cos(y) + math.sin(r) * math.sin(p) * math.sin(y),
             math.sin(r) * math.cos(p) * math.cos(y) - math.cos(r) * math.sin(p) * math.sin(y),
             math.cos(r) * math.sin(p) * math.cos(y) + math.sin(r) * math.cos(p) * math.sin(y),
             math.cos(r) * math.cos(p) * math.sin(y) - math.sin(r) * math.sin(p) * math.cos(y)]
        self.mav.set_attitude_target_send(int(self.w.t_s * 1000), self.sysid, 1, type_mask, q,
                                          0, 0, 0, thrust)

    # --- telemetry helpers ---------------------------------------------------------------------
    def roll_deg(self) -> float:
        return math.degrees(self.last("ATTITUDE").roll)

    def rel_alt_m(self) -> float:
        return float(self.last("GLOBAL_POSITION_INT").relative_alt) / 1000.0

    def airspeed(self) -> float:
        return float(self.last("VFR_HUD").airspeed)

    def cog_deg(self) -> float:
        g = self.last("GLOBAL_POSITION_INT")
        return math.degrees(math.atan2(g.vy, g.vx)) % 360.0

    def mode(self) -> int:
        return int(self.last("HEARTBEAT").custom_mode)


def angle_diff_deg(a: float, b: float) -> float:
    return (a - b + 180.0) % 360.0 - 180.0
