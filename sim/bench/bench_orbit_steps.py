"""Where the Table II errors come from: the exact desired orbit's steps.

Flies Cases 1-3 on the kinematic backend with exact orbits (as ``relay-sim table --orbits
exact``), NMPC and LVFG, and splits every sample into *steady* (the desired orbit at the
true convoy position has not stepped by more than ``STEP_M`` between two samples, in height
or in its centre's offset from the convoy, during the last ``SETTLE_S``) and *after a step*. Reports the mean orbit-distance and height errors over
all samples (the Table II figures), over the steady samples only, and how much of each case
is steady. It shows whether the guidance misses the targets while tracking a steady orbit or
only while the orbit it must follow jumps faster than the Table I envelope allows.

``python -m sim.bench orbit_steps [--quick]`` (quick: Case 2 only).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

STEP_M = 5.0  # a step: centre or height moves more than this between two 0.5 s samples
SETTLE_S = 5.0  # samples within this long after a step count as "after a step"


def steady_mask(t_s: NDArray[np.float64], offset_xy_m: NDArray[np.float64],
                height_m: NDArray[np.float64], step_m: float = STEP_M,
                settle_s: float = SETTLE_S) -> NDArray[np.bool_]:
    """True at samples with no orbit step (> step_m between consecutive samples in height or
    in the centre's offset from the convoy) in the ``settle_s`` before them (the step's own
    sample included)."""
    t = np.asarray(t_s, dtype=float)
    c = np.asarray(offset_xy_m, dtype=float)
    h = np.asarray(height_m, dtype=float)
    jump = np.zeros(len(t), dtype=bool)
    if len(t) > 1:
        dc = np.hypot(*np.diff(c, axis=0).T)
        dh = np.abs(np.diff(h))
        # a NaN (no orbit) counts as a step: nothing steady to track
        jump[1:] = ~((dc <= step_m) & (dh <= step_m))
    steady = np.ones(len(t), dtype=bool)
    for i in np.flatnonzero(jump):
        steady[(t >= t[i]) & (t < t[i] + settle_s)] = False
    return steady


def run(quick: bool) -> dict[str, Any]:
    import argparse

    from companion.params import load_default_params
    from gcs_bridge.urban import load_default_map
    from sim.commands.run_cmd import resolve_orbits
    from sim.metrics import errors
    from sim.scenarios import run_case

    params = load_default_params()
    umap = load_default_map()
    src, label = resolve_orbits(argparse.Namespace(orbits="exact", table=None), umap, params)
    cases = ("case2",) if quick else ("case1", "case2", "case3")
    rows: list[dict[str, Any]] = []
    table: list[list[str]] = []
    for case in cases:
        for guidance in ("nmpc", "lvfg"):
            r = run_case(case, guidance, params, umap=umap, orbit_source=src, orbits_label=label)
            res = r.result
            e = errors(res, params)
            offset = res.orbit_centre_xy_m - res.convoy_xy_m
            steady = steady_mask(res.t_s, offset, res.orbit_height_m)
            d, h = e["orbit_distance_m"], e["height_m"]
            dc = np.hypot(*np.diff(offset, axis=0).T)
            dh = np.abs(np.diff(res.orbit_height_m))
            row = {
                "case": case, "guidance": guidance, "samples": int(len(steady)),
                "steady_fraction": float(steady.mean()),
                "orbit_distance_m": float(np.nanmean(d)),
                "orbit_distance_steady_m": float(np.nanmean(d[:, steady])),
                "height_m": float(np.nanmean(h)),
                "height_steady_m": float(np.nanmean(h[:, steady])),
                "centre_steps": int(np.sum(dc > STEP_M)), "height_steps": int(np.sum(dh > STEP_M)),
                "largest_centre_step_m": float(np.nanmax(dc)),
                "largest_height_step_m": float(np.nanmax(dh)),
            }
            rows.append(row)
            table.append([f"{case} {guidance}: orbit distance all / steady",
                          f"{row['orbit_distance_m']:.2f} / {row['orbit_distance_steady_m']:.2f}",
                          "m"])
            table.append([f"{case} {guidance}: height all / steady",
                          f"{row['height_m']:.2f} / {row['height_steady_m']:.2f}", "m"])
            table.append([f"{case} {guidance}: steady samples",
                          f"{100 * row['steady_fraction']:.0f}", "%"])
            if guidance == "nmpc":
                table.append([f"{case}: orbit steps > {STEP_M:g} m, centre / height (largest)",
                              f"{row['centre_steps']} / {row['height_steps']} "
                              f"({row['largest_centre_step_m']:.0f} / "
                              f"{row['largest_height_step_m']:.0f} m)", "per case"])
    return {"step_m": STEP_M, "settle_s": SETTLE_S, "orbits": label, "runs": rows,
            "table": table}
