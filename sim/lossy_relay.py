"""A lossy UDP relay of our own, between a companion and an autopilot (emulator or SITL).

The companion sends to the relay's ``front`` port (``udpout:127.0.0.1:<front>``); the relay
forwards every datagram to the autopilot's UDP port from its ``back`` socket and sends the
autopilot's replies back to whoever last sent to the front. In both directions each
datagram may be dropped (``loss``), held for ``latency_s`` plus a random ``jitter_s``
(a jitter larger than the packet spacing reorders them), or dropped because it falls in
the ``outage`` window. Deterministic: one seeded RNG, and time comes from an injectable
``now`` (simulator time in tests, so 300 ms means 300 simulated ms). Bounded: at most
``max_queue`` datagrams wait per direction (the oldest is dropped beyond, counted).
Loopback only: any other address is refused.

``transform_down`` may rewrite what the autopilot sends (e.g. :class:`sim.faults.GpsNoise`).
Drive it with :meth:`LossyRelay.pump` from your own loop, or :meth:`start` a thread.
"""

from __future__ import annotations

import contextlib
import heapq
import random
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field


class RelayError(ValueError):
    """Bad relay settings (the message says which)."""


@dataclass(frozen=True, slots=True)
class LinkFaults:
    loss: float = 0.0  # probability a datagram is dropped, each direction
    latency_s: float = 0.0
    jitter_s: float = 0.0  # uniform extra delay in [0, jitter_s): reorders when large
    outage: tuple[float, float] | None = None  # [start, end) in ``now`` time: all dropped
    max_queue: int = 2000

    def __post_init__(self) -> None:
        if not 0.0 <= self.loss <= 1.0:
            raise RelayError(f"loss {self.loss} not in [0, 1]")
        if self.latency_s < 0 or self.jitter_s < 0:
            raise RelayError("latency_s and jitter_s must be >= 0")
        if self.latency_s + self.jitter_s > 60.0:
            raise RelayError("latency + jitter above 60 s is not a link, it is an outage")
        if self.outage is not None and not self.outage[0] < self.outage[1]:
            raise RelayError(f"outage {self.outage} must be (start, end) with start < end")
        if not 1 <= self.max_queue <= 100_000:
            raise RelayError(f"max_queue {self.max_queue} not in 1..100000")


@dataclass
class RelayCounts:
    forwarded: dict[str, int] = field(default_factory=lambda: {"up": 0, "down": 0})
    lost: dict[str, int] = field(default_factory=lambda: {"up": 0, "down": 0})
    outage: dict[str, int] = field(default_factory=lambda: {"up": 0, "down": 0})
    overflow: dict[str, int] = field(default_factory=lambda: {"up": 0, "down": 0})
    reordered: dict[str, int] = field(default_factory=lambda: {"up": 0, "down": 0})


def _loopback(host: str) -> str:
    if not host.startswith("127.") and host != "localhost":
        raise RelayError(f"the relay only works on loopback (127.0.0.0/8), not {host!r}")
    return "127.0.0.1" if host == "localhost" else host


class LossyRelay:
    """Context manager. ``front_port`` 0 picks a free port (see :attr:`front_port`)."""

    def __init__(self, target: tuple[str, int], faults: LinkFaults, *, front_port: int = 0,
                 host: str = "127.0.0.1", seed: int = 0,
                 now: Callable[[], float] = time.monotonic,
                 transform_down: Callable[[bytes], bytes] | None = None) -> None:
        self.target = (_loopback(target[0]), int(target[1]))
        self.faults = faults
        self.now = now
        self.rng = random.Random(seed)
        self.counts = RelayCounts()
        self.transform_down = transform_down  # rewrite autopilot -> companion datagrams
        self._front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._front.bind((_loopback(host), front_port))
            self._back.bind((_loopback(host), 0))
        except OSError as exc:
            self.close()
            raise RelayError(f"cannot bind the relay on {host}:{front_port}: {exc}") from exc
        for s in (self._front, self._back):
            s.setblocking(False)
        self._client: tuple[str, int] | None = None
        self._queues: dict[str, list[tuple[float, int, bytes]]] = {"up": [], "down": []}
        self._seq = 0
        self._last_sent_seq = {"up": -1, "down": -1}
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    @property
    def front_port(self) -> int:
        return int(self._front.getsockname()[1])

    def __enter__(self) -> LossyRelay:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self.stop()
        for s in (self._front, self._back):
            with contextlib.suppress(OSError):
                s.close()

    def set_faults(self, faults: LinkFaults) -> None:
        """Change the faults on the fly (e.g. start/stop a loss period)."""
        with self._lock:
            self.faults = faults

    # --- the work ---------------------------------------------------------------------------
    def _admit(self, direction: str, data: bytes, t: float) -> None:
        f = self.faults
        c = self.counts
        if f.outage is not None and f.outage[0] <= t < f.outage[1]:
            c.outage[direction] += 1
            return
        if f.loss > 0 and self.rng.random() < f.loss:
            c.lost[direction] += 1
            return
        due = t + f.latency_s + (self.rng.random() * f.jitter_s if f.jitter_s > 0 else 0.0)
        q = self._queues[direction]
        if len(q) >= f.max_queue:
            q.remove(min(q, key=lambda e: e[1]))  # the oldest one goes
            heapq.heapify(q)
            c.overflow[direction] += 1
        self._seq += 1
        heapq.heappush(q, (due, self._seq, data))

    def pump(self) -> int:
        """Receive what is waiting, forward what is due; returns datagrams forwarded."""
        with self._lock:
            t = self.now()
            for sock, direction in ((self._front, "up"), (self._back, "down")):
                for _ in range(1000):
                    try:
                        data, addr = sock.recvfrom(65535)
                    except (BlockingIOError, InterruptedError):
                        break
                    except OSError:
                        break  # ICMP unreachable from a peer that went away
                    if direction == "up":
                        self._client = addr
                    elif addr != self.target:
                        continue  # only the autopilot may answer through the back socket
                    elif self.transform_down is not None:
                        data = self.transform_down(data)
                    self._admit(direction, data, t)
            n = 0
            for direction, q in self._queues.items():
                while q and q[0][0] <= t:
                    _, seq, data = heapq.heappop(q)
                    if seq < self._last_sent_seq[direction]:
                        self.counts.reordered[direction] += 1
                    self._last_sent_seq[direction] = max(seq, self._last_sent_seq[direction])
                    dest = self.target if direction == "up" else self._client
                    if dest is None:
                        continue
                    sock = self._back if direction == "up" else self._front
                    with contextlib.suppress(OSError):
                        sock.sendto(data, dest)
                        self.counts.forwarded[direction] += 1
                        n += 1
            return n

    def start(self, period_s: float = 0.001) -> None:
        """Pump in a daemon thread every ``period_s`` of wall time."""
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, args=(period_s,),
                                            name="lossy-relay", daemon=True)
            self._thread.start()

    def _run(self, period_s: float) -> None:
        while not self._stop.is_set():
            self.pump()
            self._stop.wait(period_s)

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self._thread = None
