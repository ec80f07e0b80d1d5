"""Ground truth of a running mission, read from the world's truth log as it grows.

The simulator world (:mod:`sim.mission_world`) writes each vehicle's true state every 0.1 s
of simulator time. :class:`TruthTail` follows that file, samples it every ``Ts`` of mission
time (the paper's metric samples) and, with the exact line-of-sight test of
``gcs_bridge.feasible``, counts out-of-communication samples per following UAV and for both
at once: the live figure the progress line shows and the one the report starts from.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


@dataclass(slots=True)
class TruthSamples:
    """Ground truth at the metric sample times ``t_s`` (mission time, route time 0 = 0)."""

    t_s: list[float] = field(default_factory=list)
    convoy_xy_m: list[tuple[float, float]] = field(default_factory=list)
    uav: dict[int, list[list[float]]] = field(default_factory=dict)  # sysid -> rows
    in_comm: dict[int, list[bool]] = field(default_factory=dict)
    mode: dict[int, list[str]] = field(default_factory=dict)

    def out_counts(self, ids: tuple[int, ...]) -> tuple[list[int], int]:
        per = [sum(1 for ok in self.in_comm.get(i, []) if not ok) for i in ids]
        cols = [self.in_comm.get(i, []) for i in ids]
        n = min((len(c) for c in cols), default=0)
        both = sum(1 for k in range(n) if not any(c[k] for c in cols))
        return per, both


# columns of a truth row kept per sample: x, y, z, chi, gamma, v, roll
ROW = ("x", "y", "z", "chi", "gamma", "v", "roll")


class TruthTail:
    """Incremental reader of the truth log; ``poll()`` whenever convenient."""

    def __init__(self, path: Path, route: Any, umap: Any, r_com_max_m: float,
                 antenna_m: float, ts_s: float, follower_ids: tuple[int, ...]) -> None:
        self.path = path
        self.route = route
        self.umap = umap
        self.r_com = r_com_max_m
        self.antenna_m = antenna_m
        self.ts = ts_s
        self.ids = follower_ids
        self.t0_s: float | None = None  # sim time of route time 0 (set when the convoy starts)
        self.end_s: float | None = None  # mission time of the last sample
        self.samples = TruthSamples()
        self.last: dict[str, Any] | None = None  # newest truth record
        self._prev: dict[str, Any] | None = None
        self._pos = 0
        self._buf = ""
        self._next_k = 0

    def convoy_at(self, t_mission_s: float) -> tuple[float, float]:
        x, y = self.route.position_at(t_mission_s)
        return float(x), float(y)

    def poll(self) -> None:
        try:
            with self.path.open("r") as f:
                f.seek(self._pos)
                chunk = f.read()
                self._pos = f.tell()
        except OSError:
            return
        self._buf += chunk
        *lines, self._buf = self._buf.split("\n")
        for line in lines:
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
            except ValueError:
                continue
            self._take(rec)

    def _take(self, rec: dict[str, Any]) -> None:
        prev, self._prev, self.last = self._prev, rec, rec
        if self.t0_s is None or prev is None:
            return
        while True:
            tm = self._next_k * self.ts
            if self.end_s is not None and tm > self.end_s + 1e-9:
                return
            t_sim = self.t0_s + tm
            if t_sim > rec["t"] + 1e-9:
                return
            if t_sim < prev["t"] - 1e-9:  # started late: skip samples before the log
                self._next_k += 1
                continue
            self._sample(tm, t_sim, prev, rec)
            self._next_k += 1

    def _sample(self, tm: float, t_sim: float, a: dict[str, Any], b: dict[str, Any]) -> None:
        from gcs_bridge.feasible import exact_visible

        span = b["t"] - a["t"]
        w = 0.0 if span <= 0 else (t_sim - a["t"]) / span
        rows_a = {r["id"]: r for r in a["v"]}
        s = self.samples
        cx, cy = self.convoy_at(tm)
        s.t_s.append(round(tm, 6))
        s.convoy_xy_m.append((cx, cy))
        pts = []
        for r in b["v"]:
            ra = rows_a.get(r["id"], r)
            row = []
            for k in ROW:
                va, vb = float(ra[k]), float(r[k])
                if k == "chi":  # interpolate angles the short way round
                    vb = va + math.remainder(vb - va, 2 * math.pi)
                row.append(va + w * (vb - va))
            s.uav.setdefault(r["id"], []).append(row)
            s.mode.setdefault(r["id"], []).append(str(r.get("mode", "")))
            if r["id"] in self.ids:
                pts.append((r["id"], row[0:3]))
        if pts:
            vis = exact_visible(self.umap, np.array([cx, cy, self.antenna_m]),
                                np.array([p for _, p in pts], dtype=float), self.r_com)
            for (i, _), ok in zip(pts, vis):
                s.in_comm.setdefault(i, []).append(bool(ok))

    def out_counts(self) -> tuple[list[int], int]:
        return self.samples.out_counts(self.ids)
