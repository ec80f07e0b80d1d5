"""Orbit tables: build time on the real map, load and lookup cost, fidelity.

``python -m sim.bench tables`` builds the default map's table with the default settings
(``--workers 2``, as ``relay-gcs tables build`` does), times ``OrbitTable.load`` and
``lookup`` for N = 1, 6 (the NMPC horizon) and 1000 positions, and runs the fidelity check
on 1000 held-out positions. ``--quick`` uses a 240 m x 240 m sub-area and 200 positions.
Tables are written under ``build/bench/`` (caches, never committed).
"""

from __future__ import annotations

import statistics
import timeit
from pathlib import Path
from typing import Any

import numpy as np

from companion.orbit_table import OrbitTable
from companion.params import load_default_params

OUT = Path("build/bench/tables_default.tbl")


def _cpu_s() -> float:
    import resource

    a = resource.getrusage(resource.RUSAGE_SELF)
    b = resource.getrusage(resource.RUSAGE_CHILDREN)
    return a.ru_utime + a.ru_stime + b.ru_utime + b.ru_stime


def _lookup_us(table: OrbitTable, n: int, rng: np.random.Generator) -> float:
    b = table.bounds_m
    q = rng.uniform(b[:2], b[2:], (n, 2))
    number = max(20, 20000 // n)
    runs = timeit.repeat(lambda: table.lookup(q), number=number, repeat=15)
    return statistics.median(runs) / number * 1e6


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
        fid = check_table(table, umap, params, n=200 if quick else 1000, seed=7)
    f = fid.figures
    where = "sub-area 240x240 m" if quick else "whole map 1060x650 m"
    rows: list[list[Any]] = [
        [f"build time ({where}, workers 2)", round(t["total"], 1), "s"],
        ["  exact orbits on the 4 m grid", round(t["exact_orbits"], 1), "s"],
        ["  GP tiles", round(t["gp"], 1), "s"],
        ["build CPU time (all processes)", round(cpu, 1), "s"],
        ["tiles / training nodes with an orbit", f"{rep.n_tiles} / {rep.n_train_ok}", ""],
        ["valid cells (1 m grid)", f"{rep.n_valid} / {rep.n_cells}", ""],
        ["table file size", round(OUT.stat().st_size / 2**20, 1), "MiB"],
        ["load + verify (median)", round(load_s * 1e3, 1), "ms"],
        ["lookup N=1 (median)", round(us[1], 2), "us/call"],
        ["lookup N=6 (median)", round(us[6], 2), "us/call"],
        ["lookup N=1000 (median)", round(us[1000], 1), "us/call"],
        ["height RMSE / p95 (GP mean)", f"{f['height_rmse_m']:.2f} / {f['height_p95_m']:.2f}", "m"],
        ["centre RMSE / p95", f"{f['centre_rmse_m']:.2f} / {f['centre_p95_m']:.2f}", "m"],
        [f"truly feasible (k={f['height_inflate_std']:g})", round(f["feasible_fraction"], 4), ""],
        ["truly feasible (GP mean height)", round(f["feasible_fraction_gp_mean_height"], 4), ""],
        ["looked-up height bias", round(f["looked_up_height_bias_m"], 2), "m"],
        ["coverage / false valid", f"{f['coverage']:.4f} / {f['false_valid']}", ""],
    ]
    return {"table": rows, "build": rep.as_dict(), "build_cpu_s": cpu, "lookup_us": us,
            "fidelity": f}
