"""The paper's scenarios on the default map: Cases 1-3 (70 s, 45 s, 40 s) and Case 1 with
a no-fly zone (the paper's Fig. 8), flown on the kinematic backend with either guidance.

Routes are the shipped ``gcs_bridge/data/routes/case1..3.csv`` (made by
:mod:`sim.route_gen`); orbits come from the exact geometry (:class:`gcs_bridge.orbit.
ExactOrbitSource`, cached per position) or from an orbit table file (what the board flies
with); the metrics always use the exact orbit and the exact LOS test as ground truth.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from companion.datatypes import OrbitSource
from companion.guidance import Guidance, NoFlyZone
from companion.lvfg import Lvfg
from companion.params import Params
from sim.kinematic import CachedOrbitSource, ConvoyRoute, SimResult, run_closed_loop

GUIDANCES = ("nmpc", "lvfg")


@dataclass(frozen=True, slots=True)
class Scenario:
    name: str
    route: str  # built-in route name
    duration_s: float
    no_fly: tuple[NoFlyZone, ...] = ()
    description: str = ""


SCENARIOS: dict[str, Scenario] = {
    "case1": Scenario("case1", "case1", 70.0, description="Case 1: 70 s, diagonal street then east"),
    "case2": Scenario("case2", "case2", 45.0, description="Case 2: 45 s, the long east-west street"),
    "case3": Scenario("case3", "case3", 40.0, description="Case 3: 40 s, a bend between blocks"),
    "case1-nfz": Scenario(
        "case1-nfz", "case1", 70.0,
        no_fly=(NoFlyZone(centre_x_m=275.0, centre_y_m=155.0, radius_m=20.0),),
        description="Case 1 with a circular no-fly zone across the orbit at about 20 s (Fig. 8)",
    ),
}
TABLE_CASES = ("case1", "case2", "case3")


def scenario(name: str) -> Scenario:
    if name not in SCENARIOS:
        raise ValueError(f"unknown case {name!r} (known: {', '.join(SCENARIOS)})")
    return SCENARIOS[name]


def load_case_route(sc: Scenario) -> ConvoyRoute:
    from gcs_bridge.routes import builtin_route

    r = builtin_route(sc.route)
    return ConvoyRoute(t_s=np.asarray(r.t_s, dtype=float),
                       xy_m=np.column_stack([r.x_m, r.y_m]).astype(float), name=sc.route)


def make_guidance(kind: str, params: Params, **kw: Any) -> Guidance:
    """The law ``kind`` with its constructor keywords ``kw`` (e.g. the NMPC's
    ``terminal_turn``, LVFG's ``avoid_zones``)."""
    if kind == "nmpc":
        from companion.nmpc import Nmpc

        return Nmpc(params, max_no_fly=max(4, kw.pop("max_no_fly", 4)), **kw)
    if kind == "lvfg":
        return Lvfg(params, **kw)
    raise ValueError(f"guidance must be one of {', '.join(GUIDANCES)}, got {kind!r}")


def exact_orbits(umap: Any, params: Params) -> CachedOrbitSource:
    from gcs_bridge.orbit import ExactOrbitSource

    return CachedOrbitSource(ExactOrbitSource(umap, params))


def table_orbits(path: Path, umap: Any) -> OrbitSource:
    from companion.orbit_table import OrbitTable

    return CachedOrbitSource(OrbitTable.load(path, expected_map_hash=umap.map_hash))


@dataclass(slots=True)
class CaseRun:
    scenario: Scenario
    guidance: str
    orbits: str  # "exact" or "table:<path>"
    result: SimResult
    metrics: dict[str, Any]
    wall_s: float
    backend: str


def run_case(
    name: str,
    guidance: str,
    params: Params,
    *,
    umap: Any | None = None,
    orbit_source: OrbitSource | None = None,
    orbits_label: str = "exact",
    truth: CachedOrbitSource | None = None,
    progress: Callable[[int, int], None] | None = None,
    **nmpc_kw: Any,
) -> CaseRun:
    """Fly one scenario with one guidance law; metrics against the exact orbits."""
    from sim.metrics import table2_row

    if umap is None:
        from gcs_bridge.urban import load_default_map

        umap = load_default_map()
    sc = scenario(name)
    route = load_case_route(sc)
    truth = truth or exact_orbits(umap, params)
    src = orbit_source or truth
    t0 = time.perf_counter()
    gs = [make_guidance(guidance, params, **dict(nmpc_kw)) for _ in range(2)]
    backend = str(getattr(gs[0], "backend", "python"))
    res = run_closed_loop(gs, route, src, params, duration_s=sc.duration_s, no_fly=sc.no_fly,
                          progress=progress)
    wall = time.perf_counter() - t0
    from sim.metrics import visible_mask

    vis = visible_mask(res, umap, params)
    flown: dict[str, Any] | None = None
    if src is not truth:  # score against the exact orbits at the true convoy positions
        flown = table2_row(res, umap, params, visible=vis)
        look = truth.lookup(res.convoy_xy_m)
        res.orbit_centre_xy_m, res.orbit_height_m = look.centre_xy_m, look.height_m
        res.orbit_valid = np.asarray(look.valid, dtype=bool)
    metrics = table2_row(res, umap, params, visible=vis)
    if flown is not None:
        # the same run scored against the orbits it flew by (the table's), as the paper's
        # GP-table runs were
        metrics["vs_flown_orbits"] = {k: flown[k] for k in ("orbit_distance_m", "height_m",
                                                            "angular_separation_deg")}
    metrics["no_fly_min_clearance_m"] = no_fly_clearance(res, sc.no_fly)
    metrics["counters"] = res.counters
    st = res.solve_time_s.ravel()
    metrics["solve_ms"] = {"median": float(np.median(st) * 1e3), "p99": float(np.percentile(st, 99) * 1e3)}
    return CaseRun(sc, guidance, orbits_label, res, metrics, wall, backend)


def no_fly_clearance(res: SimResult, zones: tuple[NoFlyZone, ...]) -> float | None:
    """Smallest horizontal distance outside a zone's edge over the 50 Hz track (negative =
    inside), or None without zones."""
    if not zones:
        return None
    d = [np.hypot(res.fine_xyz_m[..., 0] - z.centre_x_m, res.fine_xyz_m[..., 1] - z.centre_y_m) - z.radius_m
         for z in zones]
    return float(min(np.min(x) for x in d))
