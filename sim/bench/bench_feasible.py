"""Feasible area + desired orbit: agreement with the exact LOS test on the real map, time
per convoy position (single and batched, 1 and 2 threads), a whole 4 m grid over the real
map and over a generated 1 km^2 district (62,500 positions), and how much lower the
largest-inscribed-circle centre puts the orbit than the paper's mean centre.

``python -m sim.bench feasible`` (``--quick`` for a smoke run)."""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np

from companion.params import Params, load_default_params
from gcs_bridge.feasible import FeasibleArea, exact_visible
from gcs_bridge.feasible_check import agreement_study, ball_points, street_positions
from gcs_bridge.orbit import desired_orbit, desired_orbits
from gcs_bridge.urban import UrbanMap, load_default_map
from gcs_bridge.urban.synthetic import generated_district


def _grid(umap: UrbanMap, step: float) -> np.ndarray:
    x0, y0, x1, y1 = umap.bounds
    gx, gy = np.meshgrid(np.arange(x0 + step / 2, x1, step), np.arange(y0 + step / 2, y1, step))
    return np.column_stack([gx.ravel(), gy.ravel()])


def _timed(fn: Any, reps: int) -> tuple[float, float, Any]:
    """Median wall and CPU seconds over ``reps`` calls, and the last result."""
    walls, cpus = [], []
    res = None
    for _ in range(reps):
        w, c = time.perf_counter(), time.process_time()
        res = fn()
        walls.append(time.perf_counter() - w)
        cpus.append(time.process_time() - c)
    return float(np.median(walls)), float(np.median(cpus)), res


def _with_centre(p: Params, centre: str) -> Params:
    return dataclasses.replace(p, orbit=dataclasses.replace(p.orbit, centre=centre))


def run(quick: bool) -> dict[str, Any]:
    params = load_default_params()
    umap = load_default_map()
    rng = np.random.default_rng(0)
    res: dict[str, Any] = {"azimuth_step_deg": params.feasible.azimuth_step_deg,
                           "map_hash": umap.map_hash}
    table: list[list[Any]] = []
    desired_orbits(umap, street_positions(umap, 200, rng), params, workers=2)  # warm the JIT

    # --- agreement with the exact test -------------------------------------------------
    npos, nper = (40, 100) if quick else (200, 100)
    for mode in ("ray", "sector"):
        t0 = time.perf_counter()
        rep = agreement_study(umap, params, npos, nper, seed=1, mode=mode)
        res[f"agreement_{mode}"] = dataclasses.asdict(rep) | {"agreement": rep.agreement,
                                                             "wall_s": time.perf_counter() - t0}
        table += [
            [f"agreement ({mode}), {rep.points} pts / {npos} positions", round(100 * rep.agreement, 3), "%"],
            [f"disagreements ({mode}) area-only / exact-only", f"{rep.area_only} / {rep.exact_only}", "points"],
            [f"disagreements ({mode}) > 2 m from area / exact boundary",
             f"{rep.far_from_area_boundary} / {rep.far_from_exact_boundary}", "points"],
        ]

    # --- per position ------------------------------------------------------------------
    pos = street_positions(umap, 100 if quick else 400, rng)
    w, _c, _ = _timed(lambda: [desired_orbit(umap, xy, params) for xy in pos], 3)
    table.append(["desired_orbit, one call per street position", round(1e3 * w / len(pos), 3), "ms"])
    w, _c, _ = _timed(lambda: [FeasibleArea.build(umap, xy, params) for xy in pos[:100]], 3)
    table.append(["FeasibleArea.build (full 3-D area object)", round(1e3 * w / 100, 3), "ms"])
    pts = ball_points(np.array([*pos[0], 2.0]), 300.0, 20_000, rng)
    w, _c, _ = _timed(lambda: exact_visible(umap, np.array([*pos[0], 2.0]), pts, 300.0), 3)
    table.append(["exact_visible per point (300 m range ball)", round(1e6 * w / len(pts), 2), "us"])

    # --- whole grids -------------------------------------------------------------------
    grid = _grid(umap, 4.0)
    if quick:
        grid = grid[::8]
    w1, c1, g1 = _timed(lambda: desired_orbits(umap, grid, params, workers=1), 1 if quick else 3)
    w2, c2, g2 = _timed(lambda: desired_orbits(umap, grid, params, workers=2), 1 if quick else 3)
    street = int(np.sum(g1.reason_code != 10))
    res["real_grid"] = {"positions": len(grid), "street_positions": street, "ok": int(g1.ok.sum()),
                        "wall_1_s": w1, "cpu_1_s": c1, "wall_2_s": w2, "cpu_2_s": c2}
    assert np.array_equal(g1.height_m[g1.ok], g2.height_m[g2.ok])
    table += [
        [f"real map 4 m grid: {len(grid)} positions ({street} in streets), 1 thread", round(w1, 2), "s"],
        ["  per grid position, 1 thread (CPU)", round(1e3 * c1 / len(grid), 4), "ms"],
        ["  per street position, 1 thread (CPU)", round(1e3 * c1 / max(street, 1), 4), "ms"],
        ["  same grid, 2 threads (wall)", round(w2, 2), "s"],
        ["  orbit found / median / max h_d",
         f"{g1.ok.sum()} / {np.nanmedian(g1.height_m):.1f} / {np.nanmax(g1.height_m):.1f}", "pos / m / m"],
    ]
    dist = generated_district(seed=3, size_m=1000.0)
    g = _grid(dist, 4.0)
    if quick:
        g = g[::8]
    wg, cg, gg = _timed(lambda: desired_orbits(dist, g, params, workers=2), 1)
    res["generated_1km2"] = {"positions": len(g), "wall_2_s": wg, "cpu_s": cg, "ok": int(gg.ok.sum())}
    table += [
        [f"generated 1 km^2 district, 4 m grid ({len(g)} positions), 2 threads", round(wg, 2), "s"],
        ["  CPU per position", round(1e3 * cg / len(g), 4), "ms"],
    ]

    # --- inscribed centre versus the paper's mean -------------------------------------------
    sub = _grid(umap, 4.0)[:: (40 if quick else 8)]
    wm, _, mean = _timed(lambda: desired_orbits(umap, sub, params, workers=2), 1)
    wi, _, ins = _timed(lambda: desired_orbits(umap, sub, _with_centre(params, "inscribed"), workers=2), 1)
    both = mean.ok & ins.ok
    drop = mean.height_m[both] - ins.height_m[both]
    res["inscribed_vs_mean"] = {
        "positions": len(sub), "both_ok": int(both.sum()),
        "only_inscribed_ok": int(np.sum(ins.ok & ~mean.ok)),
        "lower_fraction": float(np.mean(drop > 0)), "mean_drop_m": float(drop.mean()),
        "median_drop_m": float(np.median(drop)), "p95_drop_m": float(np.percentile(drop, 95)),
        "max_drop_m": float(drop.max()), "mean_h_mean_m": float(mean.height_m[both].mean()),
        "mean_h_inscribed_m": float(ins.height_m[both].mean()),
        "wall_mean_s": wm, "wall_inscribed_s": wi,
    }
    r = res["inscribed_vs_mean"]
    table += [
        [f"inscribed vs mean centre ({both.sum()} positions): lower at", round(100 * r["lower_fraction"], 1), "% of positions"],
        ["  mean / p95 / max height saved", f"{r['mean_drop_m']:.2f} / {r['p95_drop_m']:.1f} / {r['max_drop_m']:.1f}", "m"],
        ["  mean h_d mean-centre -> inscribed", f"{r['mean_h_mean_m']:.2f} -> {r['mean_h_inscribed_m']:.2f}", "m"],
        ["  positions with an orbit only with the inscribed centre", r["only_inscribed_ok"], "positions"],
        ["  time per position mean / inscribed (2 threads)",
         f"{1e3 * wm / len(sub):.3f} / {1e3 * wi / len(sub):.3f}", "ms"],
    ]
    res["table"] = table
    return res
