"""One injectable clock.

Tests move a :class:`ManualClock` by hand; SITL follows simulator time (a clock fed from
telemetry); flight uses :class:`MonotonicClock`. The companion loop sleeps only through its
clock, never through ``time.sleep`` directly.
"""

from __future__ import annotations

import threading
import time
from typing import Protocol


class Clock(Protocol):
    def now(self) -> float:
        """Seconds on this clock's time base."""
        ...

    def sleep_until(self, t_s: float) -> None:
        """Block until ``now() >= t_s`` (returns at once if already past)."""
        ...


class MonotonicClock:
    """Flight clock: ``time.monotonic``."""

    def now(self) -> float:
        return time.monotonic()

    def sleep_until(self, t_s: float) -> None:
        while True:
            dt = t_s - time.monotonic()
            if dt <= 0:
                return
            time.sleep(min(dt, 0.05))


class ManualClock:
    """Test clock: time moves only when ``advance`` or ``sleep_until`` is called."""

    def __init__(self, start_s: float = 0.0) -> None:
        self._t = float(start_s)

    def now(self) -> float:
        return self._t

    def advance(self, dt_s: float) -> None:
        if dt_s < 0:
            raise ValueError("a clock never goes backwards")
        self._t += dt_s

    def sleep_until(self, t_s: float) -> None:
        self._t = max(self._t, float(t_s))


class ExternalClock:
    """A clock driven by an outside time source (e.g. simulator time from telemetry).

    ``set(t)`` is called by whoever receives the time; ``sleep_until`` waits (in wall time,
    politely) until that source has passed ``t_s`` or ``wall_timeout_s`` elapses, so a stalled
    simulator cannot hang the caller forever.
    """

    def __init__(self, start_s: float = 0.0, wall_timeout_s: float = 5.0) -> None:
        self._t = float(start_s)
        self._cond = threading.Condition()
        self._wall_timeout_s = wall_timeout_s

    def now(self) -> float:
        with self._cond:
            return self._t

    def set(self, t_s: float) -> None:
        with self._cond:
            if t_s > self._t:
                self._t = float(t_s)
                self._cond.notify_all()

    def sleep_until(self, t_s: float) -> None:
        deadline = time.monotonic() + self._wall_timeout_s
        with self._cond:
            while self._t < t_s:
                left = deadline - time.monotonic()
                if left <= 0:
                    return
                self._cond.wait(min(left, 0.05))
