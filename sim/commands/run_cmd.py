"""``relay-sim run CASE --guidance nmpc|lvfg``: fly one scenario on the kinematic backend and
print its Table II figures (``--json`` for machines)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

DEFAULT_TABLE = Path("build/tables/default.tbl")


def add_arguments(p: argparse.ArgumentParser) -> None:
    from sim.scenarios import GUIDANCES, SCENARIOS

    p.add_argument("case", choices=sorted(SCENARIOS), help="scenario: " + "; ".join(
        f"{k}: {v.description}" for k, v in SCENARIOS.items()))
    p.add_argument("--guidance", choices=GUIDANCES, default="nmpc", help="guidance law (default nmpc)")
    p.add_argument("--orbits", choices=("auto", "exact", "table"), default="auto",
                   help="desired orbits the UAVs fly by: exact geometry, or the orbit table "
                        f"(--table); auto = table if {DEFAULT_TABLE} exists, else exact")
    p.add_argument("--table", type=Path, default=DEFAULT_TABLE, help=f"orbit table file (default {DEFAULT_TABLE})")
    p.add_argument("--params", type=Path, default=None, help="parameter file (default params/default.toml)")
    p.add_argument("--horizon", type=int, default=None, help="NMPC horizon N (default params.nmpc.horizon)")
    p.add_argument("--plots", type=Path, default=None, help="write Fig. 8-style plots into this folder")
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")


def resolve_orbits(args: argparse.Namespace, umap: Any, params: Any) -> tuple[Any, str]:
    """(orbit source or None for exact, label)."""
    from sim.scenarios import table_orbits

    mode = args.orbits
    if mode == "auto":
        mode = "table" if args.table.is_file() else "exact"
    if mode == "exact":
        return None, "exact"
    if not args.table.is_file():
        raise FileNotFoundError(f"orbit table {args.table} not found (build one with relay-gcs tables, or use --orbits exact)")
    return table_orbits(args.table, umap), f"table:{args.table}"


def run(args: argparse.Namespace) -> int:
    from companion.params import ParamsError, load_default_params, load_params
    from gcs_bridge.urban import load_default_map
    from sim.scenarios import run_case

    try:
        params = load_params(args.params) if args.params else load_default_params()
    except ParamsError as exc:
        print(f"relay-sim run: {exc}", file=sys.stderr)
        return 2
    if args.horizon is not None and not 1 <= args.horizon <= 200:
        print("relay-sim run: --horizon must be in [1, 200]", file=sys.stderr)
        return 2
    umap = load_default_map()
    try:
        src, label = resolve_orbits(args, umap, params)
    except (FileNotFoundError, ValueError) as exc:
        print(f"relay-sim run: {exc}", file=sys.stderr)
        return 2

    def progress(i: int, n: int) -> None:
        if not args.json and (i % 20 == 0 or i == n):
            print(f"\r  {args.case} {args.guidance}: tick {i}/{n}", end="" if i < n else "\n",
                  file=sys.stderr, flush=True)

    kw: dict[str, Any] = {}
    if args.horizon is not None and args.guidance == "nmpc":
        kw["horizon"] = args.horizon
    r = run_case(args.case, args.guidance, params, umap=umap, orbit_source=src, orbits_label=label,
                 progress=progress, **kw)
    doc = {"case": args.case, "guidance": args.guidance, "orbits": label, "backend": r.backend,
           "wall_s": round(r.wall_s, 2), "metrics": r.metrics}
    if args.plots:
        from sim.plots import fig8

        doc["plots"] = [str(p) for p in fig8(r.result, umap, params, args.plots,
                                             title=f"{args.case} {args.guidance.upper()} ({label})",
                                             no_fly=r.scenario.no_fly)]
    if args.json:
        print(json.dumps(doc, indent=2, default=float))
        return 0
    print(format_metrics(doc))
    return 0


def format_metrics(doc: dict[str, Any]) -> str:
    from sim.report import METRIC_LABELS

    m = doc["metrics"]
    lines = [f"{doc['case']} / {doc['guidance'].upper()} (orbits: {doc['orbits']}, solver backend: "
             f"{doc['backend']}, {doc['wall_s']} s wall)"]
    for key, label in METRIC_LABELS.items():
        v = m[key]
        s = f"{v[0]}/{v[1]} ({v[2]})" if isinstance(v, list) else f"{v:.2f}"
        lines.append(f"  {label:48s} {s}")
    if m.get("vs_flown_orbits"):
        f = m["vs_flown_orbits"]
        lines.append(f"  {'vs the orbits flown: distance / height (m)':48s} {f['orbit_distance_m']:.2f} / "
                     f"{f['height_m']:.2f}")
    if m.get("no_fly_min_clearance_m") is not None:
        lines.append(f"  {'no-fly zone: smallest clearance (m, <0 = inside)':48s} {m['no_fly_min_clearance_m']:.2f}")
    c = m["counters"]
    tot = {k: sum(x.get(k, 0) for x in c) for k in c[0]} if c else {}
    lines.append(f"  {'guidance ticks ok/suboptimal/failed/late':48s} {tot.get('ok')}/{tot.get('suboptimal')}/"
                 f"{tot.get('failed')}/{tot.get('late')}; fallbacks shift {tot.get('fallback_shift')}, "
                 f"LVFG {tot.get('fallback_lvfg')}")
    lines.append(f"  {'solve time per UAV per tick median/p99 (ms)':48s} {m['solve_ms']['median']:.2f}/"
                 f"{m['solve_ms']['p99']:.2f}")
    return "\n".join(lines)
