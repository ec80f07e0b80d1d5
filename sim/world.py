"""One process stepping one or more emulated vehicles; simulator time drives everything.

Pacing: ``speedup=1`` is real time, ``speedup=K`` runs K times faster than real time, and
``speedup=None`` runs as fast as the CPU allows. Telemetry carries simulator time
(``time_boot_ms`` = sim ms since the world started; SYSTEM_TIME's unix time = epoch + sim
time), and when given Zenoh options the world publishes its time on
``companion.messages.key_sim_clock(mission)``.

In-process use (tests, the scenario runner)::

    with World([VehicleConfig(udp_port=0, tcp_port=0, boot_delay_s=2)], speedup=None) as w:
        port = w.vehicles[0].udp_port
        w.run_for(5.0)            # step 5 simulated seconds now, in this thread
        w.start()                 # or: run in a background thread until w.stop()
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from companion import messages
from sim.autopilot.core import Personality, Vehicle, VehicleConfig
from sim.fdm import FdmError, FdmState
from sim.mavlink_endpoint import MavlinkEndpoint, Telemetry

DT_S = 1.0 / 60.0  # autopilot/world tick (JSBSim runs two 1/120 s steps per tick)
CLOCK_PERIOD_S = 0.05  # sim-clock publication period on Zenoh


def make_personality(name: str) -> Personality:
    if name == "ardupilot":
        from sim.autopilot.ardupilot import ArduPlane

        ap: Personality = ArduPlane()
        return ap
    if name == "px4":
        from sim.autopilot.px4 import Px4

        px: Personality = Px4()
        return px
    raise ValueError(f"personality {name!r} must be 'ardupilot' or 'px4'")


@dataclass(slots=True)
class SimVehicle:
    vehicle: Vehicle
    endpoint: MavlinkEndpoint
    telemetry: Telemetry

    @property
    def udp_port(self) -> int | None:
        return self.endpoint.udp_port

    @property
    def tcp_port(self) -> int | None:
        return self.endpoint.tcp_port

    @property
    def sysid(self) -> int:
        return self.vehicle.cfg.system_id


class World:
    """Context manager owning the vehicles, their sockets and (optionally) a Zenoh session."""

    def __init__(
        self,
        vehicles: Sequence[VehicleConfig],
        *,
        speedup: float | None = 1.0,
        zenoh_options: Any = None,
        mission: str = "demo",
        epoch_unix_s: float | None = None,
        signing_key: bytes | None = None,
    ) -> None:
        if not vehicles:
            raise ValueError("a world needs at least one vehicle")
        if speedup is not None and not (0.01 <= speedup <= 10000.0):
            raise ValueError(f"speedup {speedup!r} must be in 0.01..10000 (or None: as fast "
                             "as possible)")
        ids = [c.system_id for c in vehicles]
        if len(set(ids)) != len(ids):
            raise ValueError(f"system ids must differ, got {ids}")
        self.speedup = speedup
        self.t_s = 0.0
        self.ticks = 0
        self.vehicles: list[SimVehicle] = []
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._session: Any = None
        self._pub: Any = None
        self._next_clock_s = 0.0
        self.error: BaseException | None = None
        epoch = time.time() if epoch_unix_s is None else epoch_unix_s
        try:
            for cfg in vehicles:
                v = Vehicle(cfg, make_personality(cfg.personality))
                ep = MavlinkEndpoint(cfg.system_id, cfg.port_udp(), cfg.port_tcp(),
                                     signing_key=signing_key)
                self.vehicles.append(SimVehicle(v, ep, Telemetry(v, ep, epoch)))
            if zenoh_options is not None:
                from companion.zenoh_session import open_session

                self._session = open_session(zenoh_options)
                self._pub = self._session.declare_publisher(messages.key_sim_clock(mission))
        except BaseException:
            self.close()
            raise
        self._wall0 = time.monotonic()
        self._t0 = 0.0

    # --- lifecycle ------------------------------------------------------------------------------
    def __enter__(self) -> World:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        try:
            self.stop()
        finally:
            self._close_all()

    def _close_all(self) -> None:
        for sv in self.vehicles:
            sv.endpoint.close()
            sv.vehicle.fdm.close()
        if self._pub is not None:
            with contextlib.suppress(Exception):
                self._pub.undeclare()
            self._pub = None
        if self._session is not None:
            with contextlib.suppress(Exception):
                self._session.close()
            self._session = None

    # --- stepping --------------------------------------------------------------------------------
    def step(self) -> None:
        """One tick (1/60 s of simulator time) for every vehicle; never sleeps."""
        with self._lock:
            t = self.t_s
            for sv in self.vehicles:
                for msg in sv.endpoint.poll():
                    sv.vehicle.t_s = t
                    sv.telemetry.handle(msg)
                sv.telemetry.flush()
            self.ticks += 1
            self.t_s = t = self.ticks * DT_S
            for sv in self.vehicles:
                try:
                    sv.vehicle.step(t, DT_S)
                except FdmError as exc:  # one diverged aircraft must not stop the others
                    sv.vehicle.crash(sv.vehicle._state, f"Crash: {exc}")
                sv.telemetry.tick(t)
            if self._pub is not None and t >= self._next_clock_s:
                self._next_clock_s = t + CLOCK_PERIOD_S
                self._pub.put(messages.encode_sim_clock(t))

    def states(self) -> list[FdmState]:
        """Ground truth of every vehicle, read consistently (safe from any thread)."""
        with self._lock:
            return [sv.vehicle.state() for sv in self.vehicles]

    def _pace(self) -> None:
        if self.speedup is None:
            if self.ticks % 30 == 0:
                time.sleep(0)  # let other threads (clients in this process) run
            return
        target = self._wall0 + (self.t_s - self._t0) / self.speedup
        delay = target - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        elif delay < -1.0:  # fell behind by more than a second: do not try to catch up
            self._wall0, self._t0 = time.monotonic(), self.t_s

    def reset_pacing(self) -> None:
        self._wall0, self._t0 = time.monotonic(), self.t_s

    def run_for(self, sim_s: float, paced: bool = True) -> None:
        """Step ``sim_s`` simulated seconds in the calling thread (paced by ``speedup``)."""
        end = self.t_s + sim_s - 1e-9
        self.reset_pacing()
        while self.t_s < end and not self._stop.is_set():
            self.step()
            if paced:
                self._pace()

    def run_until(self, pred: Callable[[], bool], timeout_sim_s: float, paced: bool = True) -> bool:
        """Step until ``pred()`` is true (checked every tick) or the sim timeout passes."""
        end = self.t_s + timeout_sim_s
        self.reset_pacing()
        while self.t_s < end:
            if pred():
                return True
            self.step()
            if paced:
                self._pace()
        return bool(pred())

    def start(self) -> None:
        """Run in a background thread until :meth:`stop` (or close)."""
        if self._thread is not None:
            return
        self._stop.clear()
        self.reset_pacing()

        def loop() -> None:
            try:
                while not self._stop.is_set():
                    self.step()
                    self._pace()
            except BaseException as exc:  # surfaced to the owner through .error
                self.error = exc

        self._thread = threading.Thread(target=loop, name="sim-world", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        if self._thread is not None:
            self._stop.set()
            self._thread.join(timeout=5.0)
            self._thread = None
        if self.error is not None:
            err, self.error = self.error, None
            raise RuntimeError(f"sim world stopped with an error: {err!r}") from err

    def wait_sim(self, sim_s: float, wall_timeout_s: float = 60.0) -> None:
        """From another thread: wait until the world's clock has advanced ``sim_s``."""
        end = self.t_s + sim_s
        deadline = time.monotonic() + wall_timeout_s
        while self.t_s < end:
            if self.error is not None or time.monotonic() > deadline:
                raise TimeoutError(f"sim time did not reach {end:.1f} s (at {self.t_s:.1f} s)")
            time.sleep(0.002)
