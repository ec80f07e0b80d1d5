"""How the shipped convoy routes (``gcs_bridge/data/routes/case1..3.csv``) were made.

Streets of the default map are the cells of a 1 m grid at least ``clearance_m`` from every
building footprint; a route is the cheapest street path (cost 1 + k / clearance, so it keeps
to the middle of the street) from a start to an end, smoothed, and played at a constant
convoy speed, sampled every 0.5 s. ``python -m sim.route_gen`` rewrites the three files
(deterministic); the tests check every shipped point against the map.
"""

from __future__ import annotations

import argparse
import heapq
import math
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from gcs_bridge.urban import UrbanMap, load_default_map

FloatArray = NDArray[np.float64]
ROUTES_DIR = Path(__file__).resolve().parent.parent / "gcs_bridge" / "data" / "routes"

# case -> (start xy, via xy, end xy, speed m/s, duration s): the paper's 70 s, 45 s, 40 s
CASES: dict[str, tuple[tuple[float, float], tuple[float, float], tuple[float, float], float, float]] = {
    "case1": ((200.0, 30.0), (350.0, 110.0), (650.0, 220.0), 7.0, 70.0),
    "case2": ((430.0, 390.0), (640.0, 335.0), (800.0, 290.0), 7.0, 45.0),
    "case3": ((520.0, 215.0), (640.0, 255.0), (760.0, 235.0), 6.0, 40.0),
}


def clearance_grid(umap: UrbanMap, step_m: float = 1.0) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(xs, ys, clearance (ny, nx) in m) over the map bounds: distance to the nearest
    building footprint (0 inside one)."""
    x0, y0, x1, y1 = umap.bounds
    xs = np.arange(x0, x1 + 1e-9, step_m)
    ys = np.arange(y0, y1 + 1e-9, step_m)
    gx, gy = np.meshgrid(xs, ys)
    inside = (umap.building_at(np.column_stack([gx.ravel(), gy.ravel()])) >= 0).reshape(gx.shape)
    clear = ndimage.distance_transform_edt(~inside) * step_m
    return xs, ys, np.asarray(clear, dtype=float)


def _nearest_street(clear: FloatArray, ij: tuple[int, int], need: float) -> tuple[int, int]:
    ok = np.argwhere(clear >= need)
    d = np.hypot(ok[:, 0] - ij[0], ok[:, 1] - ij[1])
    i, j = ok[int(np.argmin(d))]
    return int(i), int(j)


def street_path(clear: FloatArray, a: tuple[int, int], b: tuple[int, int], need: float) -> list[tuple[int, int]]:
    """Cheapest 8-connected path of grid cells from a to b through cells with clearance >= need."""
    ny, nx = clear.shape
    cost = np.where(clear >= need, 1.0 + 6.0 / np.maximum(clear, 1e-3), np.inf)
    dist = np.full(clear.shape, np.inf)
    prev = np.full((*clear.shape, 2), -1, dtype=int)
    dist[a] = 0.0
    pq: list[tuple[float, int, int]] = [(0.0, a[0], a[1])]
    moves = [(di, dj, math.hypot(di, dj)) for di in (-1, 0, 1) for dj in (-1, 0, 1) if di or dj]
    while pq:
        d, i, j = heapq.heappop(pq)
        if (i, j) == b:
            break
        if d > dist[i, j]:
            continue
        for di, dj, ln in moves:
            u, v = i + di, j + dj
            if 0 <= u < ny and 0 <= v < nx and np.isfinite(cost[u, v]):
                nd = d + ln * cost[u, v]
                if nd < dist[u, v]:
                    dist[u, v] = nd
                    prev[u, v] = (i, j)
                    heapq.heappush(pq, (nd, u, v))
    if not np.isfinite(dist[b]):
        raise RuntimeError(f"no street path from {a} to {b}")
    path = [b]
    while path[-1] != a:
        i, j = prev[path[-1]]
        path.append((int(i), int(j)))
    return path[::-1]


def make_route(umap: UrbanMap, case: str, clearance_m: float = 3.0, ts_s: float = 0.5) -> FloatArray:
    """Rows (t_s, x_m, y_m) of one case's route."""
    start, via, end, speed, duration = CASES[case]
    xs, ys, clear = clearance_grid(umap)
    step = xs[1] - xs[0]

    def cell(p: tuple[float, float]) -> tuple[int, int]:
        return _nearest_street(clear, (int(round((p[1] - ys[0]) / step)), int(round((p[0] - xs[0]) / step))), clearance_m + 2)

    pts: list[tuple[int, int]] = []
    for a, b in ((start, via), (via, end)):
        seg = street_path(clear, cell(a), cell(b), clearance_m)
        pts += seg if not pts else seg[1:]
    xy = np.array([[xs[j], ys[i]] for i, j in pts], dtype=float)
    return play(umap, xy, speed, duration, ts_s, case)


def play(umap: UrbanMap, xy: FloatArray, speed: float, duration: float, ts_s: float = 0.5,
         name: str = "route") -> FloatArray:
    """Rows (t_s, x_m, y_m): a street path (cell centres) smoothed and driven at ``speed``."""
    # smooth (moving average over ~9 m), keep the ends
    k = 9
    pad = np.vstack([np.repeat(xy[:1], k, 0), xy, np.repeat(xy[-1:], k, 0)])
    ker = np.ones(2 * k + 1) / (2 * k + 1)
    sm = np.column_stack([np.convolve(pad[:, c], ker, mode="same")[k:-k] for c in range(2)])
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(sm, axis=0).T))])
    n = int(round(duration / ts_s)) + 1
    length = speed * duration
    if length > s[-1]:
        raise RuntimeError(f"{name}: street path is {s[-1]:.0f} m, shorter than {length:.0f} m")
    t = ts_s * np.arange(n)
    d = speed * t
    out = np.column_stack([t, np.interp(d, s, sm[:, 0]), np.interp(d, s, sm[:, 1])])
    inside = umap.building_at(out[:, 1:]) >= 0
    if np.any(inside):
        raise RuntimeError(f"{name}: {int(inside.sum())} route points inside buildings")
    return out


def random_routes(umap: UrbanMap, n: int, seed: int, speed: float = 6.5, duration: float = 45.0,
                  clearance_m: float = 3.0, span_m: tuple[float, float] = (250.0, 450.0),
                  max_tries: int = 2000) -> list[FloatArray]:
    """``n`` street routes (rows t_s, x_m, y_m) between random street points ``span_m`` apart
    in a straight line, made as the shipped cases are: held-out routes for tuning and
    benchmarks, so that nothing is tuned on Cases 1-3 alone. Deterministic in ``seed``."""
    xs, ys, clear = clearance_grid(umap)
    rng = np.random.default_rng(seed)
    ok = np.argwhere(clear >= clearance_m + 3.0)
    out: list[FloatArray] = []
    for _ in range(max_tries):
        if len(out) == n:
            break
        a = tuple(int(v) for v in ok[rng.integers(len(ok))])
        b = tuple(int(v) for v in ok[rng.integers(len(ok))])
        if not span_m[0] <= math.hypot(a[0] - b[0], a[1] - b[1]) * (xs[1] - xs[0]) <= span_m[1]:
            continue
        try:
            pts = street_path(clear, (a[0], a[1]), (b[0], b[1]), clearance_m)
            xy = np.array([[xs[j], ys[i]] for i, j in pts], dtype=float)
            out.append(play(umap, xy, speed, duration, name=f"random route {len(out)}"))
        except RuntimeError:  # no street path, too short, or smoothed into a building
            continue
    if len(out) < n:
        raise RuntimeError(f"only {len(out)} of {n} random routes after {max_tries} tries")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sim.route_gen", description=__doc__)
    ap.add_argument("--out", type=Path, default=ROUTES_DIR)
    args = ap.parse_args(argv)
    umap = load_default_map()
    args.out.mkdir(parents=True, exist_ok=True)
    for case in CASES:
        rows = make_route(umap, case)
        path = args.out / f"{case}.csv"
        with path.open("w") as f:
            f.write("t_s,x_m,y_m\n")
            for t, x, y in rows:
                f.write(f"{t:.1f},{x:.2f},{y:.2f}\n")
        print(f"{path}: {len(rows)} points, {rows[-1, 0]:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
