"""``relay-gcs tables``: build an orbit table from a map, check one against exact orbits.

Examples::

    relay-gcs tables build --map gcs_bridge/data/maps/rotterdam_delfshaven.geojson \\
        --out build/tables/delfshaven.tbl --workers 2
    relay-gcs tables build --out build/t.tbl --dask tcp://127.0.0.1:8786
    relay-gcs tables build --out build/small.tbl --area 300,200,520,420
    relay-gcs tables check build/tables/delfshaven.tbl --json
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any


def _area(text: str) -> tuple[float, float, float, float]:
    try:
        v = tuple(float(s) for s in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--area wants X0,Y0,X1,Y1 in metres, got {text!r}") from None
    if len(v) != 4 or not all(math.isfinite(a) for a in v) or v[2] <= v[0] or v[3] <= v[1]:
        raise argparse.ArgumentTypeError(f"--area wants X0,Y0,X1,Y1 with X1 > X0, Y1 > Y0, got {text!r}")
    return (v[0], v[1], v[2], v[3])


def _positive_int(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {n}")
    return n


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="tables_command", metavar="ACTION", required=True)
    b = sub.add_parser("build", help="train the GP tables and write a table file",
                       description="Exact orbits on the training grid, one GP per tile, table file.")
    b.add_argument("--map", default=None, help="map GeoJSON (default: the embedded Delfshaven map)")
    b.add_argument("--out", required=True, help="table file to write (e.g. build/tables/NAME.tbl)")
    b.add_argument("--params", default=None, help="TOML parameters (default params/default.toml)")
    b.add_argument("--workers", type=_positive_int, default=2,
                   help="local processes for the GP tiles and threads for the exact orbits (default 2)")
    b.add_argument("--dask", default=None, metavar="tcp://HOST:PORT",
                   help="run the GP tiles on this Dask scheduler instead of the local pool")
    b.add_argument("--area", type=_area, default=None, metavar="X0,Y0,X1,Y1",
                   help="only this part of the map (local metres)")
    b.add_argument("--restarts", type=int, default=0,
                   help="extra random starts of the hyper-parameter optimiser per GP (default 0: "
                        "3 only where the optimum lands on a bound)")
    b.add_argument("--hyper-subset", type=_positive_int, default=300,
                   help="training nodes per GP used to fit the hyper-parameters (default 300)")
    from gcs_bridge.tables_gp import KERNEL_CENTRE, KERNEL_HEIGHT, KERNELS

    b.add_argument("--kernel-height", choices=KERNELS, default=KERNEL_HEIGHT,
                   help=f"GP kernel for the orbit height (default {KERNEL_HEIGHT}; docs/tables.md)")
    b.add_argument("--kernel-centre", choices=KERNELS, default=KERNEL_CENTRE,
                   help=f"GP kernel for the centre offset (default {KERNEL_CENTRE})")
    b.add_argument("--no-progress", action="store_true", help="no progress bars")
    b.add_argument("--json", action="store_true", help="print the build report as JSON")
    c = sub.add_parser("check", help="fidelity of a table against exact orbits on held-out positions",
                       description="Height/centre errors and true feasibility on held-out positions.")
    c.add_argument("table", help="table file")
    c.add_argument("--map", default=None, help="map GeoJSON the table was built for (default: embedded)")
    c.add_argument("--params", default=None, help="TOML parameters the table was built with")
    c.add_argument("--n", type=_positive_int, default=1000, help="held-out positions (default 1000)")
    c.add_argument("--route", default=None, metavar="NAME|FILE",
                   help="check along a convoy route instead (built-in name like case1, or a "
                        "route file), sampled every --route-step-s")
    c.add_argument("--route-step-s", type=float, default=0.25,
                   help="route sampling step in seconds (default 0.25)")
    c.add_argument("--seed", type=int, default=7, help="random seed of the held-out positions")
    c.add_argument("--workers", type=_positive_int, default=2, help="threads for the exact orbits")
    c.add_argument("--inflate", type=float, default=None, metavar="K",
                   help="check with height = mean + K std instead of the table's K")
    c.add_argument("--any-params", action="store_true",
                   help="do not refuse a table built with other parameters")
    c.add_argument("--json", action="store_true", help="print the figures as JSON")


def _load_inputs(args: argparse.Namespace) -> tuple[Any, Any]:
    from companion.params import default_params_path, load_params
    from gcs_bridge.urban import load_default_map, load_map

    params = load_params(args.params or default_params_path())
    umap = load_map(args.map) if args.map else load_default_map()
    return umap, params


def run(args: argparse.Namespace) -> int:
    from companion.orbit_table import TableError
    from companion.params import ParamsError
    from gcs_bridge.routes import RouteError
    from gcs_bridge.tables import TablesError
    from gcs_bridge.urban.loader import MapError

    try:
        if args.tables_command == "build":
            return _build(args)
        return _check(args)
    except (TableError, TablesError, ParamsError, MapError, RouteError, OSError) as exc:
        print(f"relay-gcs tables {args.tables_command}: {exc}", file=sys.stderr)
        return 2


def _build(args: argparse.Namespace) -> int:
    from gcs_bridge.tables import build_table

    umap, params = _load_inputs(args)
    out = Path(args.out)
    if not args.no_progress and not args.json:
        print(f"building {out} for {umap.source} ({umap.n_buildings} buildings, "
              f"bounds {umap.bounds}); map hash {umap.map_hash}", file=sys.stderr)
    rep = build_table(umap, params, out, area=args.area, workers=args.workers, dask=args.dask,
                      progress=not args.no_progress, restarts=args.restarts,
                      hyper_subset=args.hyper_subset, kernel_height=args.kernel_height,
                      kernel_centre=args.kernel_centre)
    if args.json:
        print(json.dumps(rep.as_dict(), indent=2))
    else:
        t = rep.timings_s
        print(f"wrote {rep.path}: {rep.n_valid}/{rep.n_cells} valid cells, {rep.n_tiles} tiles "
              f"({rep.executor}), training {rep.n_train_ok}/{rep.n_train} nodes with an orbit; "
              f"{t['total']:.1f} s (exact orbits {t['exact_orbits']:.1f} s, GP {t['gp']:.1f} s)")
        for f in rep.tiles_failed:
            print(f"  note: {f}")
    return 0


def _check(args: argparse.Namespace) -> int:
    from companion.orbit_table import OrbitTable, table_params_hash
    from gcs_bridge.tables_check import check_table

    umap, params = _load_inputs(args)
    want_params = None if args.any_params else table_params_hash(params)
    if args.inflate is not None and not (math.isfinite(args.inflate) and args.inflate >= 0):
        print("relay-gcs tables check: --inflate must be >= 0", file=sys.stderr)
        return 2
    positions = None
    if args.route:
        from gcs_bridge.routes import builtin_route, load_route

        if not (math.isfinite(args.route_step_s) and args.route_step_s > 0):
            print("relay-gcs tables check: --route-step-s must be > 0", file=sys.stderr)
            return 2
        is_file = Path(args.route).suffix.lower() in (".csv", ".geojson", ".json")
        route = load_route(args.route) if is_file else builtin_route(args.route)
        positions = route.sample(args.route_step_s)[:, 1:]
    with OrbitTable.load(args.table, umap.map_hash, want_params,
                         height_inflate_std=args.inflate) as table:
        fid = check_table(table, umap, params, n=args.n, seed=args.seed, workers=args.workers,
                          positions=positions)
    if args.json:
        out = {"table": str(args.table), "route": args.route, **fid.as_dict()}
        print(json.dumps(out, indent=2, allow_nan=False))
    else:
        w = max(len(str(r[0])) for r in fid.table)
        for name, value, unit in fid.table:
            print(f"{str(name).ljust(w)}  {value} {unit}".rstrip())
    return 0
