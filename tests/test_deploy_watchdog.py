"""sd_notify over a real AF_UNIX datagram socket: the pets arrive, and stop when the loop hangs."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest

from companion.clock import ManualClock
from companion.watchdog import Watchdog


@pytest.fixture
def notify_socket() -> Iterator[tuple[socket.socket, str]]:
    # AF_UNIX paths are limited to ~108 bytes: pytest's tmp_path can be longer.
    d = tempfile.mkdtemp(prefix="sdn")
    path = os.path.join(d, "notify")
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    srv.bind(path)
    srv.settimeout(2.0)
    try:
        yield srv, path
    finally:
        srv.close()
        Path(path).unlink(missing_ok=True)
        os.rmdir(d)


def recv_all(srv: socket.socket, quiet_s: float) -> list[str]:
    """Every datagram until the socket has been quiet for ``quiet_s``."""
    got: list[str] = []
    srv.settimeout(quiet_s)
    while True:
        try:
            got.append(srv.recv(4096).decode())
        except TimeoutError:
            return got


def test_ready_pet_status_stopping_reach_the_socket(notify_socket):
    srv, path = notify_socket
    with Watchdog.from_environ({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "5000000"}) as wd:
        assert wd.enabled and wd.watchdog_enabled and wd.interval_s == 5.0
        assert wd.ready("links up\nsolver built")
        assert wd.tick()
        assert wd.tick("tick 2: nmpc")
        assert wd.status("holding last orbit")
        assert wd.stopping()
    msgs = recv_all(srv, 0.2)
    assert msgs == [
        "READY=1\nSTATUS=links up solver built",
        "WATCHDOG=1",
        "WATCHDOG=1\nSTATUS=tick 2: nmpc",
        "STATUS=holding last orbit",
        "STOPPING=1",
    ]
    assert wd.sent == 5 and wd.send_errors == 0


def test_abstract_namespace_socket():
    name = f"convoy-relay-test-{os.getpid()}-{threading.get_ident()}"
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    srv.bind("\0" + name)
    srv.settimeout(2.0)
    try:
        with Watchdog.from_environ({"NOTIFY_SOCKET": "@" + name}) as wd:
            assert wd.enabled and not wd.watchdog_enabled
            wd.ready()
        assert srv.recv(100) == b"READY=1"
    finally:
        srv.close()


def test_no_op_outside_systemd():
    wd = Watchdog.from_environ({})
    assert not wd.enabled and not wd.watchdog_enabled and wd.interval_s is None
    assert wd.ready() is False and wd.tick() is False and wd.stopping() is False
    assert wd.sent == 0 and wd.send_errors == 0
    wd.close()


@pytest.mark.parametrize("value", ["vsock:2:1234", "relative/path", ""])
def test_unusable_notify_socket_values_are_a_no_op(value):
    assert not Watchdog.from_environ({"NOTIFY_SOCKET": value}).enabled


def test_watchdog_pid_of_another_process_is_not_ours(notify_socket):
    _, path = notify_socket
    env = {"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "3000000", "WATCHDOG_PID": "1"}
    wd = Watchdog.from_environ(env)
    assert wd.enabled and not wd.watchdog_enabled
    env["WATCHDOG_PID"] = str(os.getpid())
    assert Watchdog.from_environ(env).watchdog_enabled
    assert not Watchdog.from_environ({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "abc"}).watchdog_enabled


def test_send_failure_is_counted_never_raised(notify_socket):
    _, path = notify_socket
    wd = Watchdog.from_environ({"NOTIFY_SOCKET": path + ".gone"})
    assert wd.tick() is False
    assert wd.send_errors == 1 and "FileNotFoundError" in wd.last_error


def test_environment_from_a_real_child_process(notify_socket):
    srv, path = notify_socket
    code = (
        "from companion.watchdog import Watchdog\n"
        "wd = Watchdog.from_environ()\n"
        "assert wd.watchdog_enabled, 'WATCHDOG_PID is this process'\n"
        "wd.ready('child'); wd.tick(); wd.stopping()\n"
    )
    # systemd sets WATCHDOG_PID to the main pid: emulate by exec'ing python in a shell.
    cmd = f'WATCHDOG_PID=$$ exec {sys.executable} -c "$CODE"'
    env = {**os.environ, "NOTIFY_SOCKET": path, "WATCHDOG_USEC": "2000000", "CODE": code}
    subprocess.run(["bash", "-c", cmd], env=env, check=True, timeout=30)
    assert recv_all(srv, 0.3) == ["READY=1\nSTATUS=child", "WATCHDOG=1", "STOPPING=1"]


class HangingLoop:
    """A 2 Hz loop of the shape companion.loop runs: work, then pet once per completed tick.
    ``hang_at`` makes the work block (a stuck solver or a dead-locked link)."""

    def __init__(self, wd: Watchdog, clock: ManualClock, hang_at: int) -> None:
        self.wd, self.clock, self.hang_at = wd, clock, hang_at
        self.hung = threading.Event()
        self.release = threading.Event()
        self.ticks = 0

    def run(self, n_ticks: int, tick_s: float = 0.5) -> None:
        t_next = self.clock.now()
        for k in range(n_ticks):
            if k == self.hang_at:
                self.hung.set()
                self.release.wait(10.0)
            self.ticks += 1
            self.wd.tick(f"tick {k}")
            t_next += tick_s
            self.clock.sleep_until(t_next)


def test_loop_pets_every_tick_and_stops_petting_when_it_hangs(notify_socket):
    srv, path = notify_socket
    wd = Watchdog.from_environ({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "2000000"})
    clock = ManualClock()
    loop = HangingLoop(wd, clock, hang_at=5)
    th = threading.Thread(target=loop.run, args=(10,), daemon=True)
    th.start()
    assert loop.hung.wait(5.0)
    before = recv_all(srv, 0.3)
    assert before == [f"WATCHDOG=1\nSTATUS=tick {k}" for k in range(5)]
    # The loop is hung: systemd would see no pet for WatchdogSec and restart the service.
    assert recv_all(srv, 0.3) == []
    assert clock.now() == pytest.approx(2.5)  # it stopped with the clock, not after it
    loop.release.set()
    th.join(5.0)
    after = recv_all(srv, 0.3)
    assert after == [f"WATCHDOG=1\nSTATUS=tick {k}" for k in range(5, 10)]
    wd.close()


def test_the_real_companion_loop_pets_and_stops_when_its_link_hangs(notify_socket, params):
    """companion.loop.Companion.run wired as `relay-companion run` wires it
    (on_tick -> Watchdog.tick), on a ManualClock, with the companion tests' fakes at the
    MAVLink/Zenoh boundary; its MAVLink link dead-locks after 4 ticks."""
    from companion.adapters import make_adapter
    from companion.datatypes import VehicleState
    from companion.loop import Companion
    from companion.lvfg import Lvfg
    from tests._companion_peer import ORIGIN
    from tests.test_companion_loop import FakeBus, FakeLink, Orbits, feed

    srv, path = notify_socket
    wd = Watchdog.from_environ({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "4000000"})
    clock = ManualClock(100.0)

    class HangingLink(FakeLink):
        hang_after = 4
        hung = threading.Event()
        release = threading.Event()

        def state(self):
            if pets[0] >= self.hang_after and not self.release.is_set():
                self.hung.set()
                self.release.wait(10.0)
            return super().state()

    pets = [0]
    link = HangingLink(clock)
    link.vs = VehicleState(stamp_s=100.0, x_m=-60.0, y_m=30.0, z_m=70.0, chi_rad=0.0,
                           gamma_rad=0.0, airspeed_m_s=20.0, mode="GUIDED", armed=True)
    bus = FakeBus()
    feed(bus, clock)

    def on_tick(d) -> None:
        pets[0] += 1
        wd.tick(f"uav1: {d.text}")

    comp = Companion(params, uav_id="uav1", orbits=Orbits(), guidance=Lvfg(params),
                     fallback=Lvfg(params), link=link, bus=bus, clock=clock, on_tick=on_tick,
                     make_adapter=lambda kind: make_adapter(kind, link, params, ORIGIN))
    stop = threading.Event()
    th = threading.Thread(target=comp.run, args=(stop,), kwargs={"max_ticks": 8}, daemon=True)
    wd.ready("uav1: flying")
    th.start()
    try:
        assert link.hung.wait(10.0), "the loop never reached the hang"
        before = recv_all(srv, 0.3)
        assert before[0] == "READY=1\nSTATUS=uav1: flying"
        pets_before = [x for x in before if x.startswith("WATCHDOG=1")]
        assert len(pets_before) == 4 and all("STATUS=uav1: " in x for x in pets_before)
        assert recv_all(srv, 0.3) == []  # hung: no pet; systemd restarts after WatchdogSec
    finally:
        link.release.set()
        th.join(10.0)
        stop.set()
    after = [x for x in recv_all(srv, 0.3) if x.startswith("WATCHDOG=1")]
    assert len(after) == 4 and pets[0] == 8  # released: it ticks (and pets) again
    wd.close()
