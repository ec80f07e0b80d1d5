"""Fidelity of an orbit table against the exact orbits on held-out convoy positions.

Held-out positions are drawn uniformly (seeded) over the table's area, off the training
grid, outside buildings. At each: the exact desired orbit (``gcs_bridge.orbit``) and the
table's lookup. Reported: RMSE / p95 / max of the height error (GP mean vs exact) and of the
centre error, coverage (exact has an orbit, table says valid), false-valid positions (table
valid, exact has none) and the fraction of looked-up orbits whose circle truly lies in the
feasible area at the looked-up (inflated) height, by ``gcs_bridge.feasible.exact_visible``
on ``circle_points`` points of the circle. The same fraction for the exact orbits themselves
is reported as the baseline the table cannot beat by regression alone.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.orbit_table import OrbitTable
from companion.params import Params

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


def circle_feasible(
    umap: Any, params: Params, convoy_xy: FloatArray, centre_xy: FloatArray,
    height_m: FloatArray, n_points: int = 72,
) -> tuple[BoolArray, FloatArray]:
    """Per position: whether every circle point is visible from the convoy antenna, and the
    fraction of circle points that are."""
    from gcs_bridge.feasible import exact_visible

    r = params.orbit.r_d_m
    ant = params.feasible.convoy_antenna_height_m
    ang = np.linspace(0.0, 2.0 * np.pi, n_points, endpoint=False)
    ring = np.column_stack([r * np.cos(ang), r * np.sin(ang)])
    ok = np.zeros(len(convoy_xy), dtype=bool)
    frac = np.zeros(len(convoy_xy))
    for i, (c, o, h) in enumerate(zip(convoy_xy, centre_xy, height_m)):
        if not (np.all(np.isfinite(o)) and np.isfinite(h)):
            continue
        pts = np.column_stack([o + ring, np.full(n_points, h)])
        vis = exact_visible(umap, np.array([c[0], c[1], ant]), pts, params.feasible.r_com_max_m)
        ok[i] = bool(vis.all())
        frac[i] = float(vis.mean())
    return ok, frac


@dataclass(slots=True)
class Fidelity:
    n_positions: int
    figures: dict[str, float] = field(default_factory=dict)
    table: list[list[Any]] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        """Figures for JSON (NaN, e.g. nothing compared, becomes None)."""
        clean = {k: (None if isinstance(v, float) and not np.isfinite(v) else v)
                 for k, v in self.figures.items()}
        return {"n_positions": self.n_positions, **clean}


def _stats(err: FloatArray) -> tuple[float, float, float]:
    if len(err) == 0:
        return float("nan"), float("nan"), float("nan")
    return (float(np.sqrt(np.mean(err**2))), float(np.percentile(np.abs(err), 95)),
            float(np.max(np.abs(err))))


def _frac(a: BoolArray) -> float:
    return float(a.mean()) if len(a) else float("nan")


def held_out_positions(umap: Any, bounds: tuple[float, float, float, float], n: int,
                       seed: int) -> FloatArray:
    """``n`` seeded uniform positions in ``bounds`` outside every building footprint."""
    rng = np.random.default_rng(seed)
    out: list[FloatArray] = []
    got = 0
    while got < n:
        p = rng.uniform(bounds[:2], bounds[2:], (2 * (n - got) + 16, 2))
        p = p[np.asarray(umap.building_at(p)) < 0]
        out.append(p)
        got += len(p)
    return np.concatenate(out)[:n]


def check_table(table: OrbitTable, umap: Any, params: Params, n: int = 1000, seed: int = 7,
                workers: int = 2, circle_points: int = 72,
                positions: FloatArray | None = None) -> Fidelity:
    """Fidelity of ``table`` on ``n`` held-out positions (see the module docstring), or on
    the given convoy ``positions`` (N, 2), e.g. samples along a route."""
    from gcs_bridge.orbit import desired_orbits

    if positions is not None:
        q = np.asarray(positions, dtype=np.float64).reshape(-1, 2)
        n = len(q)
    else:
        q = held_out_positions(umap, table.bounds_m, n, seed)
    ex = desired_orbits(umap, q, params, workers=workers)
    look = table.lookup(q)
    rec, _, _ = table.lookup_raw(q)
    ok_ex = np.asarray(ex.ok)
    both = look.valid & ok_ex
    dh = rec[both, 2] - ex.height_m[both]
    dh_inf = look.height_m[both] - ex.height_m[both]
    dc = np.linalg.norm(look.centre_xy_m[both] - ex.centre_xy_m[both], axis=1)
    feas, _ = circle_feasible(umap, params, q[look.valid], look.centre_xy_m[look.valid],
                              look.height_m[look.valid], circle_points)
    feas_mean, _ = circle_feasible(umap, params, q[look.valid], look.centre_xy_m[look.valid],
                                   rec[look.valid, 2], circle_points)
    feas_ex, _ = circle_feasible(umap, params, q[ok_ex], ex.centre_xy_m[ok_ex],
                                 ex.height_m[ok_ex], circle_points)
    h_rmse, h_p95, h_max = _stats(dh)
    c_rmse, c_p95, c_max = _stats(dc)
    fig = {
        "height_rmse_m": h_rmse, "height_p95_m": h_p95, "height_max_m": h_max,
        "height_bias_m": float(np.mean(dh)) if len(dh) else float("nan"),
        "looked_up_height_bias_m": float(np.mean(dh_inf)) if len(dh_inf) else float("nan"),
        "centre_rmse_m": c_rmse, "centre_p95_m": c_p95, "centre_max_m": c_max,
        "coverage": _frac(look.valid[ok_ex]),
        "false_valid": int((look.valid & ~ok_ex).sum()),
        "feasible_fraction": _frac(feas),
        "feasible_fraction_gp_mean_height": _frac(feas_mean),
        "feasible_fraction_exact_orbits": _frac(feas_ex),
        "n_compared": int(both.sum()),
        "n_exact_ok": int(ok_ex.sum()),
        "n_table_valid": int(look.valid.sum()),
        "height_inflate_std": table.height_inflate_std,
    }
    rows = [
        ["positions checked", n, ""],
        ["compared (both have an orbit)", fig["n_compared"], ""],
        ["height RMSE (GP mean)", round(h_rmse, 2), "m"],
        ["height p95 |error|", round(h_p95, 2), "m"],
        ["centre RMSE", round(c_rmse, 2), "m"],
        ["centre p95 error", round(c_p95, 2), "m"],
        ["coverage (exact ok -> table valid)", round(fig["coverage"], 4), ""],
        ["false valid (table valid, no exact orbit)", fig["false_valid"], ""],
        [f"truly feasible, looked-up height (k={table.height_inflate_std:g})",
         round(fig["feasible_fraction"], 4), ""],
        ["truly feasible, GP mean height", round(fig["feasible_fraction_gp_mean_height"], 4), ""],
        ["truly feasible, exact orbits (baseline)", round(fig["feasible_fraction_exact_orbits"], 4), ""],
    ]
    return Fidelity(n, fig, rows)
