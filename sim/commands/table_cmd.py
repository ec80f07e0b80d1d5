"""``relay-sim table``: Table II for both methods side by side (this project's kinematic runs
beside the paper's figures) and Fig. 8-style plots of every run."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from sim.commands.run_cmd import DEFAULT_TABLE, resolve_orbits


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, default=Path("build/results/table2"),
                   help="folder for plots and table2.json (default build/results/table2)")
    p.add_argument("--orbits", choices=("auto", "exact", "table"), default="auto",
                   help=f"orbits flown: auto = table if {DEFAULT_TABLE} exists, else exact")
    p.add_argument("--table", type=Path, default=DEFAULT_TABLE, help="orbit table file")
    p.add_argument("--params", type=Path, default=None, help="parameter file")
    p.add_argument("--no-plots", action="store_true", help="skip the plots")
    p.add_argument("--json", action="store_true", help="print the table as JSON")


def run(args: argparse.Namespace) -> int:
    from companion.params import ParamsError, load_default_params, load_params
    from gcs_bridge.urban import load_default_map
    from sim.report import METRIC_LABELS, PAPER_TABLE2
    from sim.scenarios import TABLE_CASES, exact_orbits, run_case

    try:
        params = load_params(args.params) if args.params else load_default_params()
    except ParamsError as exc:
        print(f"relay-sim table: {exc}", file=sys.stderr)
        return 2
    umap = load_default_map()
    try:
        src, label = resolve_orbits(args, umap, params)
    except (FileNotFoundError, ValueError) as exc:
        print(f"relay-sim table: {exc}", file=sys.stderr)
        return 2
    truth = exact_orbits(umap, params)
    rows: dict[str, dict[str, Any]] = {}
    for case in (*TABLE_CASES, "case1-nfz"):
        for g in ("lvfg", "nmpc"):
            if case == "case1-nfz" and g == "lvfg":
                continue  # as in the paper: the no-fly variant is an NMPC demonstration
            print(f">> {case} {g} ...", file=sys.stderr, flush=True)
            r = run_case(case, g, params, umap=umap, orbit_source=src, orbits_label=label, truth=truth)
            rows[f"{case}/{g}"] = {**r.metrics, "wall_s": round(r.wall_s, 2), "backend": r.backend}
            if not args.no_plots:
                from sim.plots import fig8

                fig8(r.result, umap, params, args.out / f"{case}-{g}",
                     title=f"{case} {g.upper()} (orbits: {label})", no_fly=r.scenario.no_fly)
    args.out.mkdir(parents=True, exist_ok=True)
    doc = {"orbits": label, "rows": rows}
    (args.out / "table2.json").write_text(json.dumps(doc, indent=2, default=float) + "\n")
    if args.json:
        print(json.dumps(doc, indent=2, default=float))
        return 0
    print(markdown_table(rows, METRIC_LABELS, PAPER_TABLE2, TABLE_CASES))
    if any("vs_flown_orbits" in r for r in rows.values()):
        print("\nthe same runs scored against the orbits flown (the table's), not the exact ones:")
        for k, row in rows.items():
            f = row.get("vs_flown_orbits")
            if f:
                print(f"  {k:16s} orbit distance {f['orbit_distance_m']:.2f} m, height {f['height_m']:.2f} m, "
                      f"angular separation {f['angular_separation_deg']:.2f} deg")
    nfz = rows.get("case1-nfz/nmpc")
    if nfz:
        print(f"\nCase 1 + no-fly zone (NMPC): orbit distance {nfz['orbit_distance_m']:.2f} m, height "
              f"{nfz['height_m']:.2f} m, out of comm {nfz['out_of_comm'][0]}/{nfz['out_of_comm'][1]} "
              f"({nfz['out_of_comm'][2]}), smallest no-fly clearance {nfz['no_fly_min_clearance_m']:.2f} m")
    print(f"\norbits flown: {label}; plots and table2.json in {args.out}")
    return 0


def _fmt(v: Any) -> str:
    if isinstance(v, list | tuple):
        return f"{v[0]}/{v[1]} ({v[2]})"
    return f"{v:.2f}"


def markdown_table(rows: dict[str, dict[str, Any]], labels: dict[str, str],
                   paper: dict[str, dict[str, tuple[Any, Any]]], cases: tuple[str, ...]) -> str:
    head = "| metric | " + " | ".join(f"C{c[-1]} {g} (paper)" for c in cases for g in ("LVFG", "NMPC")) + " |"
    lines = [head, "|---|" + "---|" * (2 * len(cases))]
    for key, label in labels.items():
        cells = []
        for c in cases:
            for col, g in enumerate(("lvfg", "nmpc")):
                got = rows.get(f"{c}/{g}", {}).get(key)
                ref = paper[key][c][col]
                cells.append(f"{_fmt(got) if got is not None else '-'} ({_fmt(ref) if not isinstance(ref, tuple) else _fmt(list(ref))})")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
