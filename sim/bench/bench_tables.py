"""Orbit tables: build time on the real map, load and lookup cost, fidelity.

``python -m sim.bench tables`` builds the default map's table with the default settings
(``--workers 2``, as ``relay-gcs tables build`` does), times ``OrbitTable.load`` and
``lookup`` for N = 1, 6 (the NMPC horizon) and 1000 positions, and runs the fidelity check
on 1000 held-out positions. ``--quick`` uses a 240 m x 240 m sub-area and 200 positions.
Tables are written under ``build/bench/`` (caches, never committed).

``python -m sim.bench.bench_tables --lookup [TABLE]`` times only the lookup on an existing
table (default: the benchmark's own, ``build/bench/tables_default.tbl``), interleaving the
current code with the previous small-N path (kept below as ``_lookup_before``) in the same
run, so the ratio holds on a noisy box.
"""

from __future__ import annotations

import argparse
import math
import statistics
import struct
import time
import timeit
from array import array
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from companion.datatypes import OrbitLookup
from companion.orbit_table import OrbitTable
from companion.params import load_default_params

OUT = Path("build/bench/tables_default.tbl")


def _cpu_s() -> float:
    import resource

    a = resource.getrusage(resource.RUSAGE_SELF)
    b = resource.getrusage(resource.RUSAGE_CHILDREN)
    return a.ru_utime + a.ru_stime + b.ru_utime + b.ru_stime


_UNPACK4 = struct.Struct("<4f").unpack_from
_NAN4 = (math.nan, math.nan, math.nan, math.nan)


def _lookup_before(table: OrbitTable, xy_m: Any) -> OrbitLookup:
    """``OrbitTable.lookup`` for <= 12 positions as it was before commit "tables: faster
    small-N lookup" (int() indices, array('d') output, the dataclass constructor): the
    reference the lookup benchmark quotes its ratio against."""
    xy = np.asarray(xy_m, dtype=np.float64)
    if xy.shape != (len(xy), 2):
        xy = xy.reshape(-1, 2)
    t: Any = table
    inv, sx, sy, hx, hy = t._inv, t._shift_x, t._shift_y, t._hi_x, t._hi_y
    k, col, row, buf = t.height_inflate_std, t._col_b, t._row_b, t._buf
    out: list[float] = []
    for x, y in xy.tolist():
        gx = x * inv - sx
        gy = y * inv - sy
        if 1.0 <= gx < hx and 1.0 <= gy < hy:
            dx, dy, h, s = _UNPACK4(buf, col[int(gx)] + row[int(gy)])
            out += (x + dx, y + dy, h + s * k, s)
        else:
            out += _NAN4
    a = np.ndarray((len(out) // 4, 4), np.float64, array("d", out))
    std = a[:, 3]
    return OrbitLookup(a[:, :2], a[:, 2], std, std == std)


def _queries(table: OrbitTable, n: int, rng: np.random.Generator) -> Any:
    b = table.bounds_m
    return rng.uniform(b[:2], b[2:], (n, 2))


def _lookup_us(table: OrbitTable, n: int, rng: np.random.Generator) -> float:
    q = _queries(table, n, rng)
    number = max(20, 20000 // n)
    runs = timeit.repeat(lambda: table.lookup(q), number=number, repeat=15)
    return statistics.median(runs) / number * 1e6


def lookup_compare(table: OrbitTable, sizes: tuple[int, ...] = (1, 6, 7, 12),
                   rounds: int = 61, seed: int = 0) -> dict[int, dict[str, float]]:
    """Per N, us per call of the current lookup (``now``) and of the previous small-N path
    (``before``): the medians over ``rounds`` blocks of ``3000 // N`` calls, the two timed
    in alternation (a few ms per block) so the other processes' load hits both alike; by
    wall clock (``*_wall``) and by this process's CPU clock (``*_cpu``: time spent
    descheduled on the shared box does not count, cache and frequency effects still do)."""
    rng = np.random.default_rng(seed)
    res: dict[int, dict[str, float]] = {}
    for n in sizes:
        q = _queries(table, n, rng)
        number = max(20, 3000 // n)
        t: dict[str, list[float]] = {k: [] for k in ("now_wall", "before_wall", "now_cpu",
                                                      "before_cpu")}
        timers = {
            "now_wall": timeit.Timer(partial(table.lookup, q)),
            "before_wall": timeit.Timer(partial(_lookup_before, table, q)),
            "now_cpu": timeit.Timer(partial(table.lookup, q), timer=time.process_time),
            "before_cpu": timeit.Timer(partial(_lookup_before, table, q), timer=time.process_time),
        }
        for _ in range(rounds):
            for k, tm in timers.items():
                t[k].append(tm.timeit(number))
        res[n] = {k: statistics.median(v) / number * 1e6 for k, v in t.items()}
    return res


def _compare_rows(cmp: dict[int, dict[str, float]]) -> list[list[Any]]:
    rows: list[list[Any]] = []
    for n, r in cmp.items():
        for clock in ("wall", "cpu"):
            a, b = r[f"now_{clock}"], r[f"before_{clock}"]
            rows.append([f"lookup N={n} ({clock} clock): now / before, same run",
                         f"{a:.2f} / {b:.2f} (x{b / a:.2f})", "us/call"])
    return rows


def run(quick: bool) -> dict[str, Any]:
    from gcs_bridge.tables import build_table
    from gcs_bridge.tables_check import check_table
    from gcs_bridge.urban import load_default_map

    params = load_default_params()
    umap = load_default_map()
    area = (300.0, 200.0, 540.0, 440.0) if quick else None
    cpu0 = _cpu_s()
    rep = build_table(umap, params, OUT, area=area, workers=2, progress=False)
    cpu = _cpu_s() - cpu0
    t = rep.timings_s
    load_s = statistics.median(
        timeit.repeat(lambda: OrbitTable.load(OUT, umap.map_hash).close(), number=1, repeat=5)
    )
    rng = np.random.default_rng(0)
    with OrbitTable.load(OUT, umap.map_hash) as table:
        us = {n: _lookup_us(table, n, rng) for n in (1, 6, 1000)}
        cmp = lookup_compare(table, (6, 7))
        fid = check_table(table, umap, params, n=200 if quick else 1000, seed=7)
    f = fid.figures
    where = "sub-area 240x240 m" if quick else "whole map 1060x650 m"
    rows: list[list[Any]] = [
        [f"build time ({where}, workers 2)", round(t["total"], 1), "s"],
        ["  exact orbits on the 4 m grid", round(t["exact_orbits"], 1), "s"],
        ["  GP tiles", round(t["gp"], 1), "s"],
        ["build CPU time (all processes)", round(cpu, 1), "s"],
        ["tiles / training nodes with an orbit", f"{rep.n_tiles} / {rep.n_train_ok}", ""],
        *([["  exact band after the GP tiles (its orbits run alongside them)",
            round(t["exact_band_after_gp"], 1), "s"]] if "exact_band_after_gp" in t else []),
        [f"valid cells ({params.tables.exact_step_m if params.tables.exact_band_m > 0 else params.tables.grid_step_m:g} m grid)",
         f"{rep.n_valid} / {rep.n_cells}", ""],
        ["table file size", round(OUT.stat().st_size / 2**20, 1), "MiB"],
        ["load + verify (median)", round(load_s * 1e3, 1), "ms"],
        ["lookup N=1 (median)", round(us[1], 2), "us/call"],
        ["lookup N=6 (median)", round(us[6], 2), "us/call"],
        ["lookup N=1000 (median)", round(us[1000], 1), "us/call"],
        *_compare_rows(cmp),
        ["height RMSE / p95 (GP mean)", f"{f['height_rmse_m']:.2f} / {f['height_p95_m']:.2f}", "m"],
        ["centre RMSE / p95", f"{f['centre_rmse_m']:.2f} / {f['centre_p95_m']:.2f}", "m"],
        [f"truly feasible (k={f['height_inflate_std']:g})", round(f["feasible_fraction"], 4), ""],
        ["truly feasible (GP mean height)", round(f["feasible_fraction_gp_mean_height"], 4), ""],
        ["looked-up height bias", round(f["looked_up_height_bias_m"], 2), "m"],
        ["coverage / false valid", f"{f['coverage']:.4f} / {f['false_valid']}", ""],
    ]
    return {"table": rows, "build": rep.as_dict(), "build_cpu_s": cpu, "lookup_us": us,
            "lookup_now_before_us": cmp, "fidelity": f}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sim.bench.bench_tables")
    ap.add_argument("--lookup", nargs="?", const=str(OUT), metavar="TABLE",
                    help="time only the lookup on an existing table (default: %(const)s)")
    ap.add_argument("--rounds", type=int, default=61, help="timing blocks per size and path")
    args = ap.parse_args(argv)
    if args.lookup is None:
        ap.error("give --lookup [TABLE] (the full benchmark runs as 'python -m sim.bench tables')")
    with OrbitTable.load(args.lookup) as table:
        cmp = lookup_compare(table, (1, 6, 7, 12), rounds=args.rounds)
        vec = {n: _lookup_us(table, n, np.random.default_rng(1)) for n in (13, 24, 1000)}
    for row in _compare_rows(cmp):
        print("  ".join(str(c) for c in row))
    for n, us in vec.items():
        print(f"lookup N={n} (vectorised path)  {us:.2f}  us/call")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
