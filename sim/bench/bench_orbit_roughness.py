"""How rough is the exact desired orbit, and is the roughness the sampling's or the city's?

``python -m sim.bench orbit_roughness [--quick]``: at N held-out convoy positions of the
default map (seeded, uniform, outside buildings; 3000, quick 600) and at each position
moved by d (0.25 m and 1 m, a seeded random direction), the exact desired orbit
(``gcs_bridge.orbit.desired_orbits``); reported: the RMS change of the height and of the
centre offset (centre minus convoy), over the pairs where both have an orbit, for the
default sampling (``feasible.azimuth_step_deg`` 0.5 deg, ``feasible.height_step_m`` 1 m) and
finer ones (0.25 and 0.1 deg; 0.5 and 0.25 m). If the roughness were a sampling artefact
it would shrink with the steps.

Then the worst pairs at d = 0.25 m (default sampling) are checked against the exact
line-of-sight test (``gcs_bridge.feasible.exact_visible``, 360 points of the circle):
whether the lower of the two orbits is truly feasible from the other position 25 cm away,
and whether that position's own Eq. 4 centre at the lower height is; plus the distance
from the convoy to the nearest facade and whether the tallest building within range
changed (the ``h_build_max + eps2`` floor stepping).

Last, what a nearest-node table could score at best: the exact orbit of the nearest node
of a 1, 0.5 and 0.25 m grid against the exact orbit at the position (1000 positions, the
tables benchmark's seed 7); and, if the tables benchmark's table exists, a hybrid: that
table's GP mean, but the exact orbit of the nearest 0.5 m node within 3 or 5 m of a facade.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np

SEED_POS, SEED_DIR = 5, 6
#: the table ``python -m sim.bench tables`` leaves behind (the hybrid rows need it)
TABLE = Path("build/bench/tables_default.tbl")


def _with_steps(params: Any, az_deg: float, dh_m: float) -> Any:
    f = dataclasses.replace(params.feasible, azimuth_step_deg=az_deg, height_step_m=dh_m)
    return dataclasses.replace(params, feasible=f)


def _pairs(umap: Any, params: Any, q: Any, ang: Any, d: float) -> tuple[Any, Any, Any, Any]:
    from gcs_bridge.orbit import desired_orbits

    q2 = q + d * np.column_stack([np.cos(ang), np.sin(ang)])
    a = desired_orbits(umap, q, params, workers=2)
    b = desired_orbits(umap, q2, params, workers=2, allow_outside=True)
    return a, b, q2, a.ok & b.ok


def _rms(a: Any, b: Any, q: Any, q2: Any, ok: Any) -> tuple[float, float]:
    dh = b.height_m[ok] - a.height_m[ok]
    do = (b.centre_xy_m[ok] - q2[ok]) - (a.centre_xy_m[ok] - q[ok])
    return float(np.sqrt(np.mean(dh**2))), float(np.sqrt(np.mean(np.sum(do**2, axis=1))))


def _mean_centre(umap: Any, params: Any, xy: Any, h: float) -> Any:
    """The Eq. 4 centre (mean of the section boundary points) of ``xy`` at height ``h``."""
    from gcs_bridge import feasible_kernels
    from gcs_bridge.feasible import MODES, index_args, n_sections, section_tables

    K: Any = feasible_kernels  # numba dispatchers
    fp = params.feasible
    n = n_sections(fp.azimuth_step_deg)
    tabs = section_tables(n)
    ia = index_args(umap)
    za, r = fp.convoy_antenna_height_m, fp.r_com_max_m
    hb = K.tallest_in_disc(xy[0], xy[1], r, *ia, umap.index.cell_hmax)
    h0 = max(params.orbit.h_min_m, hb + params.orbit.eps2_m)
    tau = (h0 - za) / math.sqrt(r * r - (h0 - za) ** 2)
    m = K.horizon_slopes(xy[0], xy[1], za, r, n, MODES["sector"], tau, tabs, *ia,
                         umap.index.cell_hmax)
    dz = h - za
    rr = math.sqrt(r * r - dz * dz)
    rho = np.where(m > 0, np.minimum(rr, dz / np.where(m > 0, m, 1.0)), rr)
    return np.array([xy[0] + np.mean(rho * tabs[2]), xy[1] + np.mean(rho * tabs[3])])


def _worst(umap: Any, params: Any, a: Any, b: Any, q: Any, q2: Any, ok: Any,
           k: int) -> dict[str, Any]:
    import shapely
    from shapely.geometry import Point

    from gcs_bridge.feasible import exact_visible

    fp, rd = params.feasible, params.orbit.r_d_m
    ring = np.linspace(0.0, 2.0 * np.pi, 360, endpoint=False)
    walls = shapely.union_all([bd.polygon.boundary for bd in umap.buildings])
    dh = np.where(ok, b.height_m - a.height_m, 0.0)
    rows, other_infeasible, own_centre_infeasible, floor_steps, near_wall = [], 0, 0, 0, 0
    for i in np.argsort(-np.abs(dh))[:k]:
        lo = a if a.height_m[i] <= b.height_m[i] else b
        p_lo, p_hi = (q[i], q2[i]) if lo is a else (q2[i], q[i])
        h = float(lo.height_m[i])

        def vis(convoy: Any, centre: Any, h: float = h) -> float:
            pts = np.column_stack([centre[0] + rd * np.cos(ring), centre[1] + rd * np.sin(ring),
                                   np.full(len(ring), h)])
            c3 = np.array([convoy[0], convoy[1], fp.convoy_antenna_height_m])
            return float(exact_visible(umap, c3, pts, fp.r_com_max_m).mean())

        v_other = vis(p_hi, lo.centre_xy_m[i])
        v_own = vis(p_hi, _mean_centre(umap, params, p_hi, h))
        step = bool(abs(a.tallest_building_m[i] - b.tallest_building_m[i]) > 1e-9)
        wall = float(walls.distance(Point(*p_lo)))
        other_infeasible += v_other < 1.0
        own_centre_infeasible += v_own < 1.0
        floor_steps += step
        near_wall += wall <= 3.0
        rows.append({"xy_m": [round(float(v), 2) for v in q[i]],
                     "heights_m": [round(float(a.height_m[i]), 1), round(float(b.height_m[i]), 1)],
                     "nearest_facade_m": round(wall, 2), "tallest_in_range_changed": step,
                     "lower_orbit_visible_from_other": round(v_other, 3),
                     "other_mean_centre_visible_at_lower_height": round(v_own, 3)})
    return {"pairs": rows, "k": k, "other_infeasible": other_infeasible,
            "own_centre_infeasible": own_centre_infeasible, "floor_steps": floor_steps,
            "within_3m_of_facade": near_wall}


def _nearest_node_floor(umap: Any, params: Any, q: Any, steps: tuple[float, ...]) -> dict[str, Any]:
    """RMSE of the exact orbit of the nearest node of a ``step`` grid against the exact
    orbit at the position: what a nearest-node table holding *exact* values would score."""
    from gcs_bridge.orbit import desired_orbits

    ex = desired_orbits(umap, q, params, workers=2)
    out = {}
    for step in steps:
        s = np.rint(q / step) * step
        sn = desired_orbits(umap, s, params, workers=2, allow_outside=True)
        ok = ex.ok & sn.ok
        dh = sn.height_m[ok] - ex.height_m[ok]
        dc = np.linalg.norm(sn.centre_xy_m[ok] - s[ok] + q[ok] - ex.centre_xy_m[ok], axis=1)
        out[f"{step:g}"] = {"height_rmse_m": float(np.sqrt(np.mean(dh**2))),
                            "centre_rmse_m": float(np.sqrt(np.mean(dc**2))), "n": int(ok.sum())}
    return out


def _hybrid(umap: Any, params: Any, table_path: Any, n: int, bands: tuple[float, ...]) -> dict[str, Any]:
    """On the tables benchmark's held-out set (seed 7): the height RMSE if the table held
    the exact orbit of the nearest 0.5 m node within ``band`` of a facade and its GP mean
    elsewhere, and how many 0.5 m street cells that would be (the exact orbits to compute)."""
    import shapely

    from companion.orbit_table import OrbitTable
    from gcs_bridge.orbit import desired_orbits
    from gcs_bridge.tables_check import circle_feasible, held_out_positions

    walls = shapely.union_all([bd.polygon.boundary for bd in umap.buildings])
    with OrbitTable.load(table_path, umap.map_hash) as t:
        q = held_out_positions(umap, t.bounds_m, n, 7)
        look = t.lookup(q)
        rec, _, _ = t.lookup_raw(q)
        bx0, by0, bx1, by1 = t.bounds_m
    ex = desired_orbits(umap, q, params, workers=2)
    wd = shapely.distance(walls, shapely.points(q))
    s = np.rint(q / 0.5) * 0.5
    sn = desired_orbits(umap, s, params, workers=2, allow_outside=True)
    gx, gy = np.meshgrid(np.arange(bx0, bx1 + 1e-9, 0.5), np.arange(by0, by1 + 1e-9, 0.5))
    cells = np.column_stack([gx.ravel(), gy.ravel()])
    cells = cells[np.asarray(umap.building_at(cells)) < 0]
    cell_pts = shapely.points(cells)
    shapely.prepare(walls)  # dwithin on the prepared facades: ~150x faster than distance
    out: dict[str, Any] = {}
    for band in bands:
        near = wd < band
        h = np.where(near & sn.ok, sn.height_m, rec[:, 2])
        ok = look.valid & ex.ok & (~near | sn.ok)
        idx = np.flatnonzero(near & sn.ok & ex.ok)
        feas, _ = circle_feasible(umap, params, q[idx], sn.centre_xy_m[idx] - s[idx] + q[idx],
                                  sn.height_m[idx])
        out[f"{band:g}"] = {
            "height_rmse_m": float(np.sqrt(np.mean((h[ok] - ex.height_m[ok]) ** 2))),
            "positions_near": int(near.sum()),
            "cells_0p5m": int(shapely.dwithin(walls, cell_pts, band).sum()),
            "near_truly_feasible_uninflated": float(feas.mean()) if len(idx) else float("nan")}
    return out


def _has_band(path: Path) -> bool:
    from companion.orbit_table import OrbitTable

    with OrbitTable.load(path, verify_data=False) as t:
        return "exact_band" in t.header.get("gp", {})


def run(quick: bool) -> dict[str, Any]:
    from companion.params import load_default_params
    from gcs_bridge.tables_check import held_out_positions
    from gcs_bridge.urban import load_default_map

    umap = load_default_map()
    p0 = load_default_params()
    n = 600 if quick else 3000
    bx0, by0, bx1, by1 = (float(v) for v in umap.bounds)
    q = held_out_positions(umap, (bx0, by0, bx1, by1), n, SEED_POS)
    ang = np.random.default_rng(SEED_DIR).uniform(0.0, 2.0 * np.pi, n)
    steps = [(0.5, 1.0), (0.25, 1.0), (0.1, 1.0), (0.5, 0.5), (0.5, 0.25)]
    if quick:
        steps = steps[:1] + steps[2:3]
    rows: list[list[Any]] = []
    sweep: dict[str, Any] = {}
    worst: dict[str, Any] = {}
    for az, dh in steps:
        p = _with_steps(p0, az, dh)
        for d in (0.25, 1.0):
            a, b, q2, ok = _pairs(umap, p, q, ang, d)
            rh, ro = _rms(a, b, q, q2, ok)
            sweep[f"az{az:g}_dh{dh:g}_d{d:g}"] = {"height_rms_m": rh, "offset_rms_m": ro,
                                                  "pairs": int(ok.sum())}
            rows.append([f"d = {d:g} m, azimuth {az:g} deg, height step {dh:g} m: height / "
                         "centre-offset RMS change", f"{rh:.2f} / {ro:.2f}", "m"])
            if (az, dh, d) == (0.5, 1.0, 0.25):
                at_floor = np.isclose(a.height_m[ok], np.maximum(
                    p.orbit.h_min_m, a.tallest_building_m[ok] + p.orbit.eps2_m))
                rows.append(["  orbits at the floor max(h_min, h_build_max + eps2)",
                             round(float(at_floor.mean()), 3), ""])
                worst = _worst(umap, p, a, b, q, q2, ok, 10 if quick else 20)
    k = worst["k"]
    rows += [
        [f"worst {k} pairs (d = 0.25 m): lower orbit truly infeasible 25 cm away",
         f"{worst['other_infeasible']} / {k}", ""],
        [f"worst {k}: that position's own Eq. 4 centre at the lower height truly infeasible",
         f"{worst['own_centre_infeasible']} / {k}", ""],
        [f"worst {k}: convoy within 3 m of a facade / tallest building in range changed",
         f"{worst['within_3m_of_facade']} / {worst['floor_steps']}", ""],
    ]
    floor = _nearest_node_floor(umap, p0, held_out_positions(umap, (bx0, by0, bx1, by1),
                                                              300 if quick else 1000, 7),
                                (1.0, 0.5, 0.25))
    for step, f in floor.items():
        rows.append([f"exact orbit of the nearest {step} m node (seed 7): height / centre RMSE",
                     f"{f['height_rmse_m']:.2f} / {f['centre_rmse_m']:.2f}", "m"])
    hybrid: dict[str, Any] = {}
    if TABLE.is_file() and not quick and not _has_band(TABLE):
        # the tables benchmark's table, if it has run and is a GP-only one (with
        # [tables] exact_band_m > 0 it already is the hybrid: docs/tables.md, step 6)
        hybrid = _hybrid(umap, p0, TABLE, 1000, (3.0, 5.0))
        for band, hb in hybrid.items():
            rows.append([f"table + exact 0.5 m node orbits within {band} m of a facade: height "
                         "RMSE / 0.5 m cells to compute / their orbits truly feasible uninflated",
                         f"{hb['height_rmse_m']:.2f} / {hb['cells_0p5m']} / "
                         f"{hb['near_truly_feasible_uninflated']:.3f}", "m / - / -"])
    return {"table": rows, "sweep": sweep, "worst": worst, "positions": n,
            "nearest_node_floor": floor, "hybrid": hybrid}
