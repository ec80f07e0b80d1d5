"""Play a :class:`~gcs_bridge.routes.Route` on the mission clock, with its future path.

``RoutePlayer(route, start_s)`` puts route time 0 at mission time ``start_s``: in the field
that is the wall time the publisher started; in SITL the scenario player uses ``start_s=0``
so the convoy is where the simulator's scenario has it (mission time = simulator seconds).
Before the start and after the end the convoy stands at the route's first / last point.
"""

from __future__ import annotations

from collections import Counter

import numpy as np

from companion.messages import TrackPoint
from gcs_bridge.routes import Route, builtin_route
from gcs_bridge.sources.base import Fix


class RoutePlayer:
    def __init__(self, route: Route, start_s: float, name: str = "") -> None:
        self.route = route
        self.start_s = float(start_s)
        self.name = name or f"route:{route.name}"
        self.counters: Counter[str] = Counter()

    @property
    def end_s(self) -> float:
        return self.start_s + float(self.route.t_s[-1])

    def finished(self, now_s: float) -> bool:
        return now_s > self.end_s

    def poll(self, now_s: float) -> list[Fix]:
        x, y = self.route.position_at(now_s - self.start_s)
        self.counters["fixes"] += 1
        return [Fix(float(now_s), float(x), float(y))]

    def planned(self, now_s: float, horizon_s: float, step_s: float) -> list[TrackPoint]:
        """Route positions every ``step_s`` after ``now_s`` up to the horizon (or route end)."""
        end = min(now_s + horizon_s, self.end_s)
        if end <= now_s or step_s <= 0:
            return []
        ts = np.arange(now_s + step_s, end + 1e-9, step_s)
        if ts.size == 0 or ts[-1] < end - 1e-6:
            ts = np.append(ts, end)
        xy = self.route.position_at(ts - self.start_s)
        return [TrackPoint(float(t), float(p[0]), float(p[1])) for t, p in zip(ts, xy)]

    def close(self) -> None:
        return None


def scenario_player(case: str, start_s: float = 0.0) -> RoutePlayer:
    """The simulator scenario's convoy: the built-in route of ``case`` on simulator time."""
    return RoutePlayer(builtin_route(case), start_s, name=f"scenario:{case}")
