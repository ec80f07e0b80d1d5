"""Held-out routes: the guidance settings judged on random street routes, not on Cases 1-3.

Cases 1-3 are three routes; a setting tuned on them may only fit them. This benchmark flies
``N_ROUTES`` random street routes of the default map (:func:`sim.route_gen.random_routes`,
45 s at 6.5 m/s, seeds ``SEEDS``) on the kinematic backend with the default orbit table,
and scores every run as Table II does (exact orbits and the exact LOS test as ground
truth). Variants:

- ``default``: params/default.toml as shipped;
- ``no preview``: the same with ``[nmpc] climb_preview_s = 0`` (the paper's stage heights);
- ``k = 2, no preview``: that, with the table's heights inflated by 2 GP std instead of the
  default's k (the defaults of session 3);
- ``LVFG``: the baseline on the default table.

Per variant: routes flown, mean orbit distance and height error over the routes, the
out-of-communication samples summed over routes and UAVs, UAV-routes with more than 2,
samples with both UAVs out, and routes with any.

``python -m sim.bench heldout [--quick]`` (quick: 4 routes of one seed, default and LVFG).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

SEEDS = (1, 2, 3)
N_ROUTES = (10, 12, 16)  # per seed: 38 routes


def _score(params: Any, umap: Any, truth: Any, source: Any, routes: list[Any],
           guidance: str) -> dict[str, Any]:
    from sim.kinematic import ConvoyRoute, run_closed_loop
    from sim.metrics import table2_row, visible_mask
    from sim.scenarios import make_guidance

    dist, hgt, ooc, over2, both, routes_both, flown = [], [], 0, 0, 0, 0, 0
    for i, rows in enumerate(routes):
        route = ConvoyRoute(t_s=rows[:, 0], xy_m=rows[:, 1:], name=f"r{i}")
        if not bool(source.lookup(route.xy_m[:1]).valid[0]):
            continue  # the table has no orbit at the start: nowhere to place the UAVs
        res = run_closed_loop([make_guidance(guidance, params) for _ in range(2)], route,
                              source, params, duration_s=float(route.t_s[-1]))
        vis = visible_mask(res, umap, params)
        look = truth.lookup(res.convoy_xy_m)
        res.orbit_centre_xy_m, res.orbit_height_m = look.centre_xy_m, look.height_m
        res.orbit_valid = np.asarray(look.valid, dtype=bool)
        m = table2_row(res, umap, params, visible=vis)
        o = m["out_of_comm"]
        flown += 1
        dist.append(m["orbit_distance_m"])
        hgt.append(m["height_m"])
        ooc += o[0] + o[1]
        over2 += int(o[0] > 2) + int(o[1] > 2)
        both += o[2]
        routes_both += int(o[2] > 0)
    return {"routes": flown, "orbit_distance_m": float(np.nanmean(dist)),
            "height_m": float(np.nanmean(hgt)), "out_of_comm": ooc, "uav_routes_over_2": over2,
            "both_out": both, "routes_with_both_out": routes_both}


def run(quick: bool) -> dict[str, Any]:
    from companion.orbit_table import OrbitTable
    from companion.params import default_params_path, load_default_params
    from gcs_bridge.urban import load_default_map
    from sim.kinematic import CachedOrbitSource
    from sim.mission_table import ensure_table
    from sim.route_gen import random_routes
    from sim.scenarios import exact_orbits

    params = load_default_params()
    umap = load_default_map()
    table = ensure_table(default_params_path(), progress=False)
    seeds = SEEDS[:1] if quick else SEEDS
    counts = (4,) if quick else N_ROUTES
    routes = [r for s, n in zip(seeds, counts, strict=True)
              for r in random_routes(umap, n, seed=s)]
    truth = exact_orbits(umap, params)

    def source(k: float | None) -> CachedOrbitSource:
        return CachedOrbitSource(OrbitTable.load(table, expected_map_hash=umap.map_hash,
                                                 height_inflate_std=k))

    no_preview = dataclasses.replace(
        params, nmpc=dataclasses.replace(params.nmpc, climb_preview_s=0.0))
    variants: list[tuple[str, Any, float | None, str]] = [
        ("default", params, None, "nmpc"),
        ("no preview", no_preview, None, "nmpc"),
        ("k = 2, no preview", no_preview, 2.0, "nmpc"),
        ("LVFG", params, None, "lvfg"),
    ]
    if quick:
        variants = [variants[0], variants[3]]
    out: dict[str, Any] = {"table": [], "routes": len(routes), "seeds": list(seeds),
                           "table_file": str(table), "variants": {}}
    for name, p, k, g in variants:
        r = _score(p, umap, truth, source(k), routes, g)
        out["variants"][name] = r
        out["table"] += [
            [f"{name}: routes flown", r["routes"], ""],
            [f"{name}: orbit distance, mean over routes", round(r["orbit_distance_m"], 2), "m"],
            [f"{name}: height, mean over routes", round(r["height_m"], 2), "m"],
            [f"{name}: out of comm. (sum, both UAVs)", r["out_of_comm"], "samples"],
            [f"{name}: UAV-routes with > 2 out", r["uav_routes_over_2"], ""],
            [f"{name}: both out at once", r["both_out"],
             f"samples ({r['routes_with_both_out']} routes)"],
        ]
    return out
