"""Table II metrics exactly as the paper defines them (``equations.md``, Table II).

Per sample (every Ts) and UAV, with the desired orbit at the convoy's position at that time:
- orbit distance error ``abs(abs(r) - r_d)`` (r: orbit centre -> UAV, horizontal), mean;
- height error ``abs(z - h_d)``, mean;
- angular separation error ``abs(Delta_d - Delta)`` where Delta in [0, pi] is the angle
  between the two UAVs about the orbit centre and Delta_d the desired one (pi), mean, deg;
- control efforts: integrals over the run of ``abs(u_v - v0)`` (m), ``abs(u_wchi)`` (rad),
  ``abs(u_wgamma)`` (rad), the command held over each Ts (mean of the UAVs' integrals);
- out of communication: samples at which a UAV is outside the true communication-feasible
  area, by the exact LOS + range test :func:`gcs_bridge.feasible.exact_visible` from the
  convoy antenna; "both" counts samples at which both UAVs are out at once.
Means are over both UAVs and all samples with a valid orbit; per-UAV figures are kept too.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.model import IUV, IUWCHI, IUWGAMMA, IX, IY, IZ
from companion.params import Params
from sim.kinematic import SimResult

BoolArray = NDArray[np.bool_]


def visible_mask(result: SimResult, umap: Any, params: Params) -> BoolArray:
    """(n_uav, T): whether each UAV is inside the true communication-feasible area."""
    from gcs_bridge.feasible import exact_visible

    n_uav, n_t = result.states.shape[:2]
    out = np.zeros((n_uav, n_t), dtype=bool)
    h_ant = params.feasible.convoy_antenna_height_m
    for i in range(n_t):
        c = np.array([result.convoy_xy_m[i, 0], result.convoy_xy_m[i, 1], h_ant])
        out[:, i] = exact_visible(umap, c, result.states[:, i, IX : IZ + 1], params.feasible.r_com_max_m)
    return out


def errors(result: SimResult, params: Params) -> dict[str, NDArray[np.float64]]:
    """Per-sample errors: orbit distance (n_uav, T), height (n_uav, T), separation (T,) rad."""
    rel = result.states[:, :, IX : IY + 1] - result.orbit_centre_xy_m[None]
    r = np.hypot(rel[..., 0], rel[..., 1])
    dist = np.abs(r - params.orbit.r_d_m)
    height = np.abs(result.states[:, :, IZ] - result.orbit_height_m[None])
    if result.states.shape[0] >= 2:
        ph = np.arctan2(rel[..., 1], rel[..., 0])
        delta = np.abs((ph[0] - ph[1] + np.pi) % (2 * np.pi) - np.pi)  # in [0, pi]
        sep = np.abs(params.mission.desired_separation_rad - delta)
    else:
        sep = np.full(result.t_s.shape, np.nan)
    return {"orbit_distance_m": dist, "height_m": height, "separation_rad": sep}


def table2_row(result: SimResult, umap: Any, params: Params, visible: BoolArray | None = None) -> dict[str, Any]:
    """One column of Table II for this run (plus per-UAV figures and the sample count)."""
    e = errors(result, params)
    ok = np.asarray(result.orbit_valid, dtype=bool) & np.isfinite(result.orbit_height_m)
    ts = params.nmpc.ts_s
    u = result.commands[:, :-1, :]  # the last sample's command is never flown
    eff_v = np.abs(u[..., IUV] - params.uav.v0_m_s).sum(axis=1) * ts
    eff_c = np.abs(u[..., IUWCHI]).sum(axis=1) * ts
    eff_g = np.abs(u[..., IUWGAMMA]).sum(axis=1) * ts
    vis = visible_mask(result, umap, params) if visible is None else visible
    out = ~vis
    n_out = [int(v) for v in out.sum(axis=1)]
    both = int(np.all(out, axis=0).sum()) if out.shape[0] >= 2 else 0

    def mean(a: NDArray[np.float64]) -> float:
        sel = a[..., ok]
        return float(np.mean(sel)) if sel.size else float("nan")

    return {
        "orbit_distance_m": mean(e["orbit_distance_m"]),
        "height_m": mean(e["height_m"]),
        "angular_separation_deg": float(np.degrees(mean(e["separation_rad"]))),
        "u_v_effort_m": float(eff_v.mean()),
        "u_chi_effort_rad": float(eff_c.mean()),
        "u_gamma_effort_rad": float(eff_g.mean()),
        "out_of_comm": [*n_out, both],
        "per_uav": {
            "orbit_distance_m": [float(np.mean(d[ok])) if ok.any() else float("nan") for d in e["orbit_distance_m"]],
            "height_m": [float(np.mean(h[ok])) if ok.any() else float("nan") for h in e["height_m"]],
            "u_v_effort_m": eff_v.tolist(),
            "u_chi_effort_rad": eff_c.tolist(),
            "u_gamma_effort_rad": eff_g.tolist(),
        },
        "samples": int(result.t_s.size),
        "samples_with_orbit": int(ok.sum()),
    }
