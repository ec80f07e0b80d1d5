"""What every convoy source gives the publisher: fixes on the mission time base.

A source is polled by the publisher with the current mission time and returns the fixes
that arrived since the last poll. A fix that must not be trusted (lost GPS fix, impossible
jump, ...) is still returned, flagged ``fix_ok=False`` with a reason, so the track can say
so; its position never enters the track as good data.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass
from typing import Protocol

from companion.messages import TrackPoint
from gcs_bridge.routes import MAX_CONVOY_SPEED_M_S


@dataclass(frozen=True, slots=True)
class Fix:
    """One convoy position (local metres) at mission time ``t_s``."""

    t_s: float
    x_m: float
    y_m: float
    fix_ok: bool = True
    reason: str = ""


class ConvoySource(Protocol):
    name: str
    counters: Counter[str]

    def poll(self, now_s: float) -> list[Fix]:
        """Fixes received (or due) up to mission time ``now_s``."""
        ...

    def planned(self, now_s: float, horizon_s: float, step_s: float) -> list[TrackPoint]:
        """The known future path after ``now_s`` (empty for a live source)."""
        ...

    def close(self) -> None: ...


class JumpGuard:
    """Flags fixes that imply a speed no ground vehicle drives.

    A flagged fix is not used as the reference; if ``reanchor_n`` flagged fixes in a row are
    consistent with each other, the guard re-anchors on them (the earlier reference was the
    outlier, e.g. a first fix before the receiver settled).
    """

    def __init__(self, max_speed_m_s: float = MAX_CONVOY_SPEED_M_S, reanchor_n: int = 3) -> None:
        self.max_speed_m_s = max_speed_m_s
        self.reanchor_n = reanchor_n
        self._last: Fix | None = None
        self._rejected: list[Fix] = []

    def _speed(self, a: Fix, b: Fix) -> float:
        dt = b.t_s - a.t_s
        d = math.hypot(b.x_m - a.x_m, b.y_m - a.y_m)
        if dt <= 0:
            return 0.0 if d < 1e-6 else math.inf
        return d / dt

    def check(self, fix: Fix) -> Fix:
        if not fix.fix_ok:
            return fix
        if self._last is None or self._speed(self._last, fix) <= self.max_speed_m_s:
            self._last = fix
            self._rejected.clear()
            return fix
        rej = self._rejected
        if rej and self._speed(rej[-1], fix) > self.max_speed_m_s:
            rej.clear()
        rej.append(fix)
        if len(rej) >= self.reanchor_n:
            self._last = fix
            rej.clear()
            return fix
        assert self._last is not None
        d = math.hypot(fix.x_m - self._last.x_m, fix.y_m - self._last.y_m)
        dt = fix.t_s - self._last.t_s
        return Fix(fix.t_s, fix.x_m, fix.y_m, False,
                   f"jump of {d:.0f} m in {dt:.2f} s (> {self.max_speed_m_s:g} m/s)")
