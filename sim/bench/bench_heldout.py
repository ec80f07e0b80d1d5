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
- ``LVFG``: the baseline on the default table;
- ``N = 12``, ``N = 20``: the default with a longer horizon (the stage weights stay
  ``params.nmpc``'s: Table I's p/6, not p/N), what Cases 1-3 alone would choose;
- ``default, no-fly zone``: the default with a 20 m no-fly zone on each route
  (:func:`no_fly_zone`: on the orbit 40 % into the route, away from the start), scored as
  above plus routes whose 50 Hz track entered it and the smallest clearance;
- ``no terminal turn, no-fly zone``: that without the NMPC's terminal safe turn (what it buys);
- ``no zone escape, no-fly zone``: the default without the zone escape re-solve;
- ``neither guard, no-fly zone``: without both (the layout of session 4);
- ``LVFG, no-fly zone``: LVFG (the approach and fallback law), which turns away from zones
  (``companion.lvfg.zone_limited_course``), and ``LVFG ignoring zones, no-fly zone``: the
  paper's law, which does not.

Per variant: routes flown, mean orbit distance and height error over the routes, the
out-of-communication samples summed over routes and UAVs, UAV-routes with more than 2,
samples with both UAVs out, and routes with any.

``python -m sim.bench heldout [--quick]`` (quick: 4 routes of one seed, default, LVFG and the
no-fly variant).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

SEEDS = (1, 2, 3)
N_ROUTES = (10, 12, 16)  # per seed: 38 routes


NO_FLY_AT = 0.4  # the no-fly variant's zone sits on the orbit flown this far into the route
NO_FLY_RADIUS_M = 20.0  # as Case 1's no-fly zone


NO_FLY_START_CLEAR_M = 30.0  # ...and at least this far outside the UAVs' start positions


def no_fly_zone(route: Any, source: Any, index: int, r_d_m: float) -> Any:
    """The no-fly variant's zone for route ``index``: a 20 m circle centred on the orbit
    circle the table gives at the convoy's position ``NO_FLY_AT`` into the route, at a bearing
    drawn from ``index`` (deterministic), so the UAVs must leave the orbit to pass it. A
    bearing whose zone lies within ``NO_FLY_START_CLEAR_M`` of where the UAVs start (the start
    orbit at phases 0 and pi) is drawn again: a zone nobody can turn away from in time tests
    the start, not the guidance. None where the table has no orbit there or no bearing fits."""
    from companion.guidance import NoFlyZone

    k = int(NO_FLY_AT * (len(route.t_s) - 1))
    look = source.lookup(route.xy_m[k:k + 1])
    first = source.lookup(route.xy_m[:1])
    if not (bool(look.valid[0]) and bool(first.valid[0])):
        return None
    from sim.kinematic import initial_states  # where run_closed_loop places the UAVs

    starts = np.array([x[:2] for x in initial_states(first.centre_xy_m[0], 0.0, r_d_m, 1.0)])
    rng = np.random.default_rng(1000 + index)
    for _ in range(20):
        bearing = rng.uniform(0.0, 2.0 * np.pi)
        c = look.centre_xy_m[0] + r_d_m * np.array([np.cos(bearing), np.sin(bearing)])
        if np.hypot(*(starts - c).T).min() >= NO_FLY_RADIUS_M + NO_FLY_START_CLEAR_M:
            return NoFlyZone(centre_x_m=float(c[0]), centre_y_m=float(c[1]),
                             radius_m=NO_FLY_RADIUS_M)
    return None


def _score(params: Any, umap: Any, truth: Any, source: Any, routes: list[Any],
           guidance: str, no_fly: bool = False, **nmpc_kw: Any) -> dict[str, Any]:
    from sim.kinematic import ConvoyRoute, run_closed_loop
    from sim.metrics import table2_row, visible_mask
    from sim.scenarios import make_guidance, no_fly_clearance

    dist, hgt, ooc, over2, both, routes_both, flown = [], [], 0, 0, 0, 0, 0
    sep, eff_v, eff_chi, not_ok, ticks = [], [], [], 0, 0
    clear: list[float] = []
    for i, rows in enumerate(routes):
        route = ConvoyRoute(t_s=rows[:, 0], xy_m=rows[:, 1:], name=f"r{i}")
        if not bool(source.lookup(route.xy_m[:1]).valid[0]):
            continue  # the table has no orbit at the start: nowhere to place the UAVs
        zones: tuple[Any, ...] = ()
        if no_fly:
            zone = no_fly_zone(route, source, i, params.orbit.r_d_m)
            if zone is None:
                continue
            zones = (zone,)
        res = run_closed_loop([make_guidance(guidance, params, **nmpc_kw) for _ in range(2)], route,
                              source, params, duration_s=float(route.t_s[-1]), no_fly=zones)
        if zones:
            c = no_fly_clearance(res, zones)
            assert c is not None  # (None only without zones)
            clear.append(c)
        vis = visible_mask(res, umap, params)
        look = truth.lookup(res.convoy_xy_m)
        res.orbit_centre_xy_m, res.orbit_height_m = look.centre_xy_m, look.height_m
        res.orbit_valid = np.asarray(look.valid, dtype=bool)
        m = table2_row(res, umap, params, visible=vis)
        o = m["out_of_comm"]
        flown += 1
        dist.append(m["orbit_distance_m"])
        hgt.append(m["height_m"])
        sep.append(m["angular_separation_deg"])
        eff_v.append(m["u_v_effort_m"])
        eff_chi.append(m["u_chi_effort_rad"])
        not_ok += sum(st not in ("ok", "suboptimal") for uav in res.status for st in uav)
        ticks += sum(len(uav) for uav in res.status)
        ooc += o[0] + o[1]
        over2 += int(o[0] > 2) + int(o[1] > 2)
        both += o[2]
        routes_both += int(o[2] > 0)
    return {"routes": flown, "orbit_distance_m": float(np.nanmean(dist)),
            "height_m": float(np.nanmean(hgt)), "out_of_comm": ooc, "uav_routes_over_2": over2,
            "both_out": both, "routes_with_both_out": routes_both,
            "angular_separation_deg": float(np.nanmean(sep)),
            "u_v_effort_m": float(np.nanmean(eff_v)), "u_chi_effort_rad": float(np.nanmean(eff_chi)),
            "fallback_ticks": not_ok, "ticks": ticks,
            "no_fly_min_clearance_m": float(min(clear)) if clear else None,
            "no_fly_entered_routes": sum(c < 0.0 for c in clear)}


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

    def horizon(n: int) -> Any:
        return dataclasses.replace(params, nmpc=dataclasses.replace(params.nmpc, horizon=n))

    # (name, params, table k, guidance, a no-fly zone per route, NMPC keywords)
    variants: list[tuple[str, Any, float | None, str, bool, dict[str, Any]]] = [
        ("default", params, None, "nmpc", False, {}),
        ("no preview", no_preview, None, "nmpc", False, {}),
        ("k = 2, no preview", no_preview, 2.0, "nmpc", False, {}),
        ("LVFG", params, None, "lvfg", False, {}),
        ("N = 12", horizon(12), None, "nmpc", False, {}),
        ("N = 20", horizon(20), None, "nmpc", False, {}),
        ("default, no-fly zone", params, None, "nmpc", True, {}),
        ("no terminal turn, no-fly zone", params, None, "nmpc", True, {"terminal_turn": False}),
        ("no zone escape, no-fly zone", params, None, "nmpc", True, {"zone_escape": False}),
        ("neither guard, no-fly zone", params, None, "nmpc", True,
         {"terminal_turn": False, "zone_escape": False}),
        ("LVFG, no-fly zone", params, None, "lvfg", True, {}),
        ("LVFG ignoring zones, no-fly zone", params, None, "lvfg", True, {"avoid_zones": False}),
    ]
    if quick:
        variants = [v for v in variants if v[0] in ("default", "LVFG", "default, no-fly zone")]
    out: dict[str, Any] = {"table": [], "routes": len(routes), "seeds": list(seeds),
                           "table_file": str(table), "variants": {}}
    for name, p, k, g, nfz, kw in variants:
        r = _score(p, umap, truth, source(k), routes, g, no_fly=nfz, **kw)
        out["variants"][name] = r
        out["table"] += [
            [f"{name}: routes flown", r["routes"], ""],
            [f"{name}: orbit distance, mean over routes", round(r["orbit_distance_m"], 2), "m"],
            [f"{name}: height, mean over routes", round(r["height_m"], 2), "m"],
            [f"{name}: out of comm. (sum, both UAVs)", r["out_of_comm"], "samples"],
            [f"{name}: UAV-routes with > 2 out", r["uav_routes_over_2"], ""],
            [f"{name}: both out at once", r["both_out"],
             f"samples ({r['routes_with_both_out']} routes)"],
            [f"{name}: angular separation error", round(r["angular_separation_deg"], 1), "deg"],
            [f"{name}: NMPC fallback ticks", r["fallback_ticks"], f"of {r['ticks']}"],
        ]
        if nfz:
            out["table"] += [
                [f"{name}: routes entering the zone", r["no_fly_entered_routes"], ""],
                [f"{name}: smallest zone clearance", round(r["no_fly_min_clearance_m"], 2), "m"],
            ]
    return out
