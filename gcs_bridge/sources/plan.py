"""A planned route for a live source: the path ahead of where the convoy really is.

The paper assumes the GCS knows the convoy's route a few steps ahead. With a live source
(MAVLink, NMEA) give the planned drive as a route file: each cycle the last good fix is
projected onto the route, and the route ahead of that point is published as the planned path,
at the route's own pace (its times), starting from now. A fix farther than ``max_off_m`` from
the route publishes no plan (counted ``off_plan``): the companions then predict from the
recent points alone, rather than fly towards a road the convoy has left.
"""

from __future__ import annotations

from collections import Counter

import numpy as np

from companion.messages import TrackPoint
from gcs_bridge.routes import Route
from gcs_bridge.sources.base import ConvoySource, Fix


def project(route: Route, x_m: float, y_m: float) -> tuple[float, float]:
    """(route time, distance) of the nearest point of the route polyline to (x, y)."""
    p0 = route.xy[:-1]
    d = np.diff(route.xy, axis=0)
    L2 = np.maximum((d * d).sum(axis=1), 1e-12)
    u = np.clip(((np.array([x_m, y_m]) - p0) * d).sum(axis=1) / L2, 0.0, 1.0)
    near = p0 + u[:, None] * d
    dist = np.hypot(near[:, 0] - x_m, near[:, 1] - y_m)
    i = int(np.argmin(dist))
    t = float(route.t_s[i] + u[i] * (route.t_s[i + 1] - route.t_s[i]))
    return t, float(dist[i])


class PlannedSource:
    """Wraps a live source; ``planned`` comes from the route ahead of the last good fix."""

    def __init__(self, source: ConvoySource, route: Route, max_off_m: float = 30.0) -> None:
        self.source = source
        self.route = route
        self.max_off_m = max_off_m
        self.name = f"{source.name}+plan:{route.name}"
        self.counters: Counter[str] = source.counters
        self._last: Fix | None = None

    def poll(self, now_s: float) -> list[Fix]:
        fixes = self.source.poll(now_s)
        for f in fixes:
            if f.fix_ok:
                self._last = f
        return fixes

    def planned(self, now_s: float, horizon_s: float, step_s: float) -> list[TrackPoint]:
        if self._last is None or step_s <= 0:
            return []
        tau, off = project(self.route, self._last.x_m, self._last.y_m)
        if off > self.max_off_m:
            self.counters["off_plan"] += 1
            return []
        end = float(self.route.t_s[-1])
        ks = np.arange(1, int(horizon_s / step_s) + 1)
        taus = np.asarray(tau + ks * step_s, dtype=np.float64)
        keep = taus <= end + 1e-9
        xy = self.route.position_at(taus[keep])
        t0 = max(now_s, self._last.t_s)
        return [TrackPoint(t0 + float(k) * step_s, float(p[0]), float(p[1])) for k, p in zip(ks[keep], xy)]

    def close(self) -> None:
        self.source.close()
