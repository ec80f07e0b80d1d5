"""SITL harness for the companion: the SITL engineer's emulator (sim.world, JSBSim + MAVLink
endpoint) in a background thread, the real MavlinkLink over UDP on 127.0.0.1, the real
OrbitTable, the real NMPC/LVFG, the Companion loop on telemetry time, a convoy feeder on sim
time, and a GCS over the emulator's TCP port for the pilot's mode changes."""

from __future__ import annotations

import contextlib
import io
import json
import math
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import pytest
from pymavlink import mavutil

from companion import messages as m
from companion.adapters import make_adapter
from companion.clock import ExternalClock
from companion.frames import GeoOrigin
from companion.loop import Companion
from companion.lvfg import Lvfg
from companion.mavlink_link import MavlinkLink, parse_connection
from companion.nmpc import Nmpc
from companion.orbit_table import OrbitTable
from companion.params import Params
from companion.zenoh_link import Received
from tests.test_companion_loop import FakeBus

mav = mavutil.mavlink

try:
    from sim.autopilot.core import DEFAULT_HOME, VehicleConfig
    from sim.world import World
except ImportError as exc:  # pragma: no cover - the emulator is another area's
    World = None
    _why = str(exc)

ORIGIN_SITL = GeoOrigin(*DEFAULT_HOME) if World is not None else None


@dataclass
class Sitl:
    world: Any
    link: MavlinkLink
    comp: Companion
    bus: FakeBus
    clock: ExternalClock
    log: io.StringIO
    convoy: Callable[[float], tuple[float, float]] | None = None
    feeding: bool = True
    stop: threading.Event = field(default_factory=threading.Event)
    gcs: Any = None

    @property
    def t(self) -> float:
        return self.clock.now()

    def wait(self, pred: Callable[[], bool], sim_s: float, wall_s: float = 60.0) -> bool:
        end, wall_end = self.t + sim_s, time.monotonic() + wall_s
        while self.t < end and time.monotonic() < wall_end:
            if pred():
                return True
            if self.world.error is not None:
                raise RuntimeError(f"sim world failed: {self.world.error!r}")
            time.sleep(0.01)
        return bool(pred())

    def lines(self) -> list[dict[str, Any]]:
        return [json.loads(x) for x in self.log.getvalue().splitlines()]

    def orbit_error(self) -> float:
        s, o = self.link.state(), self.comp.last_orbit
        if s is None or o is None:
            return math.inf
        return abs(math.hypot(s.x_m - o.centre_x_m, s.y_m - o.centre_y_m) - o.radius_m)

    def gcs_set_mode(self, custom_mode: float, sub: float = 0.0) -> None:
        """The pilot, from a GCS on the emulator's TCP port (sysid 255)."""
        self.gcs.mav.command_long_send(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1.0, custom_mode, sub,
                                       0, 0, 0, 0)

    @property
    def vehicle(self) -> Any:
        return self.world.vehicles[0].vehicle


def telemetry_link(udp_port: int, params: Params) -> tuple[ExternalClock, MavlinkLink]:
    """A MavlinkLink to 127.0.0.1:udp_port whose clock is the telemetry's simulator time
    (silence on the wall clock, as in flight)."""
    clock = ExternalClock(wall_timeout_s=1.0)
    link = MavlinkLink(parse_connection(f"udpout:127.0.0.1:{udp_port}"), clock=clock,
                       origin=ORIGIN_SITL, on_time=clock.set, use_telemetry_time=True,
                       timeout_s=params.companion.mavlink_timeout_s)
    return clock, link


def wait_first_state(link: MavlinkLink, why: str, wall_s: float = 20.0) -> None:
    t0 = time.monotonic()
    while link.state() is None and time.monotonic() - t0 < wall_s:
        time.sleep(0.02)
    assert link.state() is not None, why


def _feeder(s: Sitl) -> None:
    seq = 0
    while not s.stop.is_set():
        t = s.clock.now()
        if s.feeding and s.convoy is not None:
            seq += 1
            rec = tuple(m.TrackPoint(t - d, *s.convoy(t - d)) for d in (1.5, 1.0, 0.5, 0.0))
            s.bus.tracks.append(Received(m.ConvoyTrackMsg(seq, t, rec), t))
        s.clock.sleep_until(t + 0.5)
        if s.clock.now() <= t:
            s.stop.wait(0.01)


@contextlib.contextmanager
def sitl(params, table_path, *, personality: str = "ardupilot", speedup: float = 10.0,
         guidance: str = "nmpc", px4_method: str = "attitude",
         expect_pair: bool = False) -> Iterator[Sitl]:
    if World is None:
        pytest.skip(f"the SITL emulator (sim.world) is not importable: {_why}")
    cfg = VehicleConfig(personality=personality, udp_port=0, tcp_port=0, start="air",
                        start_alt_m=100.0, boot_delay_s=0.0)
    table = OrbitTable.load(table_path)
    with World([cfg], speedup=speedup) as w:
        sv = w.vehicles[0]
        clock, link = telemetry_link(sv.udp_port, params)
        with link, table:
            link.start()
            w.start()
            wait_first_state(link, "no telemetry from the emulator")
            bus = FakeBus(pair_alive=expect_pair)
            log = io.StringIO()
            law = Nmpc(params) if guidance == "nmpc" else Lvfg(params)
            comp = Companion(
                params, uav_id="uav1", orbits=table, guidance=law, fallback=Lvfg(params),
                link=link, clock=clock, bus=bus, log_file=log, expect_pair=expect_pair,
                make_adapter=lambda k: make_adapter(k, link, params, ORIGIN_SITL,
                                                    px4_method=px4_method),
            )
            s = Sitl(w, link, comp, bus, clock, log)
            s.gcs = mavutil.mavlink_connection(f"tcp:127.0.0.1:{sv.tcp_port}",
                                               source_system=255, source_component=190)
            threads = [threading.Thread(target=comp.run, args=(s.stop,), daemon=True),
                       threading.Thread(target=_feeder, args=(s,), daemon=True)]
            for th in threads:
                th.start()
            try:
                yield s
            finally:
                s.stop.set()
                for th in threads:
                    th.join(timeout=5)
                s.gcs.close()
                w.stop()
