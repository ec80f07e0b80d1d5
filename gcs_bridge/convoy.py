"""The convoy track publisher: source fixes -> ConvoyTrackMsg on ``<mission>/convoy/track``.

Each message carries the recent good fixes (a sliding window) and, when the source knows it,
the planned future path. ``fix_ok`` is false when the newest fix is flagged (lost GPS fix,
impossible jump) or when no good fix arrived for ``fix_timeout_s``; the recent points are
then the last good ones, so a companion can still predict and knows how old they are. A
flagged position is never put in the track. Nothing is published before the first good fix.

Time: the mission time base is wall (Unix) time in the field and simulator time in SITL,
where :class:`SimClockFollower` feeds an ExternalClock from the simulator's
``<mission>/sim/clock`` key.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from companion import messages as m
from companion.clock import Clock, ExternalClock
from gcs_bridge.sources.base import ConvoySource, Fix


class WallClock:
    """Mission time in the field: Unix time (GPS-disciplined on a fielded GCS)."""

    def now(self) -> float:
        return time.time()

    def sleep_until(self, t_s: float) -> None:
        while True:
            dt = t_s - time.time()
            if dt <= 0:
                return
            time.sleep(min(dt, 0.05))


class SimClockFollower:
    """An ExternalClock fed by the simulator's clock key. Bad payloads are counted."""

    def __init__(self, session: Any, mission: str, wall_timeout_s: float = 5.0) -> None:
        self.clock = ExternalClock(0.0, wall_timeout_s=wall_timeout_s)
        self.bad = 0
        self.received = threading.Event()
        self._sub = session.declare_subscriber(m.key_sim_clock(mission), self._on)

    def _on(self, sample: Any) -> None:
        try:
            t = m.decode_sim_clock(sample.payload.to_bytes())
        except m.PayloadError:
            self.bad += 1
            return
        self.clock.set(t)
        self.received.set()

    def close(self) -> None:
        self._sub.undeclare()


@dataclass(frozen=True, slots=True)
class TrackConfig:
    rate_hz: float = 2.0
    recent_s: float = 10.0  # window of recent points
    recent_max: int = 40
    min_spacing_s: float = 0.2  # recent points closer in time than this are thinned
    horizon_s: float = 20.0  # planned path this far ahead
    planned_step_s: float = 0.5
    fix_timeout_s: float = 2.0  # no good fix for this long: fix_ok = false

    def __post_init__(self) -> None:
        for name in ("rate_hz", "recent_s", "min_spacing_s", "planned_step_s", "fix_timeout_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive")
        if self.horizon_s < 0 or self.recent_max < 1:
            raise ValueError("horizon_s must be >= 0 and recent_max >= 1")
        if self.horizon_s / self.planned_step_s > m.MAX_POINTS - 1:
            raise ValueError(f"horizon / step gives more than {m.MAX_POINTS} planned points")


class TrackBuilder:
    """Turns source fixes into track messages (pure: no I/O, time passed in)."""

    def __init__(self, source_name: str, config: TrackConfig | None = None) -> None:
        self.config = config or TrackConfig()
        self.source_name = source_name[:120]
        self.recent: deque[m.TrackPoint] = deque()
        self.last_flag: Fix | None = None  # newest flagged fix, if newer than the last good
        self.seq = 0

    def add(self, fix: Fix) -> None:
        if not fix.fix_ok:
            self.last_flag = fix
            return
        self.last_flag = None
        c = self.config
        if self.recent and fix.t_s - self.recent[-1].t_s < c.min_spacing_s:
            if fix.t_s <= self.recent[-1].t_s:
                return
            self.recent.pop()  # keep the newest of a burst
        self.recent.append(m.TrackPoint(fix.t_s, fix.x_m, fix.y_m))
        while len(self.recent) > c.recent_max or (
            len(self.recent) > 1 and self.recent[-1].t_s - self.recent[0].t_s > c.recent_s
        ):
            self.recent.popleft()

    def status(self, now_s: float) -> tuple[bool, str]:
        if self.last_flag is not None:
            return False, self.last_flag.reason
        if not self.recent:
            return False, "no fix yet"
        age = now_s - self.recent[-1].t_s
        if age > self.config.fix_timeout_s:
            return False, f"no good fix for {age:.1f} s"
        return True, ""

    def build(self, now_s: float, planned: Sequence[m.TrackPoint] = ()) -> m.ConvoyTrackMsg | None:
        if not self.recent:
            return None
        ok, why = self.status(now_s)
        last_t = self.recent[-1].t_s
        plan = tuple(p for p in planned if p.t_s > last_t)[: m.MAX_POINTS]
        self.seq += 1
        src = self.source_name if ok else f"{self.source_name} ({why})"[:200]
        return m.ConvoyTrackMsg(self.seq, float(now_s), tuple(self.recent), plan, ok, src)


def publish_loop(
    session: Any,
    source: ConvoySource,
    clock: Clock,
    *,
    mission: str,
    config: TrackConfig | None = None,
    stop: threading.Event | None = None,
    max_messages: int | None = None,
    until_s: float | None = None,
    on_message: Callable[[m.ConvoyTrackMsg], None] | None = None,
) -> TrackBuilder:
    """Poll the source and publish at ``config.rate_hz`` on the clock until stopped.

    Declares the ``alive/gcs`` liveliness token for as long as it runs.
    """
    cfg = config or TrackConfig()
    builder = TrackBuilder(source.name, cfg)
    key = m.key_track(mission)
    period = 1.0 / cfg.rate_hz
    stop = stop or threading.Event()
    token = session.liveliness().declare_token(m.key_alive_gcs(mission))
    pub = session.declare_publisher(key)
    sent = 0
    try:
        t_next = clock.now()
        while not stop.is_set():
            now = clock.now()
            if until_s is not None and now > until_s:
                break
            for fix in source.poll(now):
                builder.add(fix)
            msg = builder.build(now, source.planned(now, cfg.horizon_s, cfg.planned_step_s))
            if msg is not None:
                pub.put(m.encode_track(msg))
                sent += 1
                if on_message is not None:
                    on_message(msg)
                if max_messages is not None and sent >= max_messages:
                    break
            t_next = max(t_next + period, now)
            clock.sleep_until(t_next)
    finally:
        pub.undeclare()
        token.undeclare()
    return builder
