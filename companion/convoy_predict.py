"""Where the convoy will be at each horizon stage time, and how stale that knowledge is.

A :class:`ConvoyTrack` holds the last accepted :class:`~companion.messages.ConvoyTrackMsg`.
``predict(times)`` answers from the GCS's planned path where it covers a time (linear
interpolation between planned points, the last recent fix joined to the first planned one),
and from a motion model elsewhere: constant velocity estimated from the last recent fixes
(a least-squares line over at most ``fit_window_s``) or, past the end of a planned path,
its last segment's velocity; speeds are capped at ``max_speed_m_s`` and the extrapolation
at ``max_extrapolate_s`` past the last known point (after that the convoy is assumed to
stop there: a guess that runs away is worse than a stale one). Pure numpy, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from companion.messages import MIN_POINT_DT_S, ConvoyTrackMsg

FloatArray = NDArray[np.float64]


class TrackRejected(ValueError):
    """A track message was refused (older than the one held, or from the far future)."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(f"{kind}: {message}")
        self.kind = kind


@dataclass(frozen=True, slots=True)
class Prediction:
    """Convoy positions (N, 2) at the asked times, and where each came from."""

    times_s: FloatArray
    xy_m: FloatArray
    from_plan: NDArray[np.bool_]
    age_s: float  # now - time of the last fix (>= 0)


class ConvoyTrack:
    """The latest convoy track and predictions from it."""

    def __init__(
        self,
        *,
        fit_window_s: float = 3.0,
        max_speed_m_s: float = 40.0,
        max_extrapolate_s: float = 10.0,
        max_future_s: float = 5.0,
    ) -> None:
        self.fit_window_s = fit_window_s
        self.max_speed_m_s = max_speed_m_s
        self.max_extrapolate_s = max_extrapolate_s
        self.max_future_s = max_future_s
        self._msg: ConvoyTrackMsg | None = None
        self._recent_t = np.zeros(0)
        self._recent_xy = np.zeros((0, 2))
        self._plan_t = np.zeros(0)
        self._plan_xy = np.zeros((0, 2))
        self._vel = np.zeros(2)

    @property
    def message(self) -> ConvoyTrackMsg | None:
        return self._msg

    @property
    def has_track(self) -> bool:
        return self._msg is not None

    @property
    def last_fix_s(self) -> float:
        """Time of the newest recent fix (-inf with no track)."""
        return float(self._recent_t[-1]) if self._msg is not None else -math.inf

    @property
    def velocity_m_s(self) -> tuple[float, float]:
        return float(self._vel[0]), float(self._vel[1])

    def age_s(self, now_s: float) -> float:
        """Seconds since the newest fix (inf with no track; never negative)."""
        if self._msg is None:
            return math.inf
        return max(0.0, now_s - self.last_fix_s)

    def update(self, msg: ConvoyTrackMsg, now_s: float) -> None:
        """Accept a validated track. Raises :class:`TrackRejected` (counted by the caller)
        for a track older than the one held (reordered delivery) or one from the future
        (a GCS clock far ahead of ours)."""
        if not msg.fix_ok:
            raise TrackRejected("no_fix", "the GCS marks this track as having no valid fix")
        last_t = msg.recent[-1].t_s
        if last_t > now_s + self.max_future_s:
            raise TrackRejected(
                "future", f"newest fix at {last_t:.2f} s is ahead of our {now_s:.2f} s"
            )
        if self._msg is not None and last_t < self.last_fix_s:
            raise TrackRejected("old", f"newest fix {last_t:.2f} s older than held one")
        self._msg = msg
        self._recent_t = np.array([p.t_s for p in msg.recent], dtype=float)
        self._recent_xy = np.array([[p.x_m, p.y_m] for p in msg.recent], dtype=float)
        planned = [p for p in msg.planned if p.t_s >= last_t + MIN_POINT_DT_S]
        self._plan_t = np.array([last_t] + [p.t_s for p in planned], dtype=float)
        self._plan_xy = np.vstack(
            [self._recent_xy[-1:], np.array([[p.x_m, p.y_m] for p in planned]).reshape(-1, 2)]
        )
        self._vel = self._fit_velocity()

    def _fit_velocity(self) -> FloatArray:
        t, xy = self._recent_t, self._recent_xy
        keep = t >= t[-1] - self.fit_window_s
        t, xy = t[keep], xy[keep]
        if len(t) < 2 or t[-1] - t[0] < 1e-6:
            if len(self._plan_t) >= 2:  # only the plan says where it is heading
                dt = self._plan_t[1] - self._plan_t[0]
                v = (self._plan_xy[1] - self._plan_xy[0]) / dt
            else:
                return np.zeros(2)
        else:
            tc = t - t.mean()
            v = (tc[:, None] * (xy - xy.mean(axis=0))).sum(axis=0) / float((tc * tc).sum())
        speed = float(np.hypot(v[0], v[1]))
        if speed > self.max_speed_m_s:
            v = v * (self.max_speed_m_s / speed)
        return np.asarray(v, dtype=float)

    def predict(self, times_s: FloatArray | list[float], now_s: float) -> Prediction:
        """Convoy xy at each time. Raises ``LookupError`` without any track."""
        if self._msg is None:
            raise LookupError("no convoy track received yet")
        t = np.asarray(times_s, dtype=float).reshape(-1)
        out = np.empty((len(t), 2))
        from_plan = np.zeros(len(t), dtype=bool)
        t_last = self.last_fix_s
        for i, ti in enumerate(t):
            if ti <= t_last:  # the past: interpolate the recent fixes (clamped at the first)
                out[i, 0] = np.interp(ti, self._recent_t, self._recent_xy[:, 0])
                out[i, 1] = np.interp(ti, self._recent_t, self._recent_xy[:, 1])
            elif len(self._plan_t) >= 2 and ti <= self._plan_t[-1]:
                out[i, 0] = np.interp(ti, self._plan_t, self._plan_xy[:, 0])
                out[i, 1] = np.interp(ti, self._plan_t, self._plan_xy[:, 1])
                from_plan[i] = True
            else:
                if len(self._plan_t) >= 2:  # beyond the plan: its last segment continues
                    t0, p0 = float(self._plan_t[-1]), self._plan_xy[-1]
                    seg_dt = float(self._plan_t[-1] - self._plan_t[-2])
                    v = (self._plan_xy[-1] - self._plan_xy[-2]) / max(seg_dt, 1e-6)
                    speed = float(np.hypot(v[0], v[1]))
                    if speed > self.max_speed_m_s:
                        v = v * (self.max_speed_m_s / speed)
                    from_plan[i] = True
                else:
                    t0, p0, v = t_last, self._recent_xy[-1], self._vel
                dt = min(ti - t0, self.max_extrapolate_s)
                out[i] = p0 + v * dt
        return Prediction(times_s=t, xy_m=out, from_plan=from_plan, age_s=self.age_s(now_s))
