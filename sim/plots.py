"""Fig. 8-style plots of a run (matplotlib, Agg): top view with the buildings, the convoy,
both UAV tracks and a few desired orbits; orbit-distance and height errors over time; the
phase difference; in/out of communication."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from companion.params import Params
from sim.kinematic import SimResult
from sim.metrics import errors, visible_mask

COLOURS = ("tab:blue", "tab:red", "tab:green", "tab:purple")


def _buildings(ax: Any, umap: Any, box: tuple[float, float, float, float]) -> None:
    x0, y0, x1, y1 = box
    for b in umap.buildings:
        minx, miny, maxx, maxy = b.polygon.bounds
        if maxx < x0 or minx > x1 or maxy < y0 or miny > y1:
            continue
        xs, ys = b.polygon.exterior.xy
        ax.fill(xs, ys, color="0.75", lw=0.3, ec="0.5")


def fig8(result: SimResult, umap: Any, params: Params, folder: Path, title: str = "",
         visible: Any | None = None, no_fly: tuple[Any, ...] = ()) -> list[Path]:
    """Write ``fig8.png`` (six panels) into ``folder``; return the paths written."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    e = errors(result, params)
    vis = visible_mask(result, umap, params) if visible is None else visible
    t = result.t_s
    fig, axs = plt.subplots(2, 3, figsize=(16, 9))
    ax = axs[0, 0]
    pts = np.vstack([result.fine_xyz_m[..., :2].reshape(-1, 2), result.convoy_xy_m])
    lo, hi = np.nanmin(pts, axis=0) - 60, np.nanmax(pts, axis=0) + 60
    _buildings(ax, umap, (lo[0], lo[1], hi[0], hi[1]))
    ax.plot(result.convoy_xy_m[:, 0], result.convoy_xy_m[:, 1], "k-", lw=2, label="convoy")
    for j in range(result.fine_xyz_m.shape[0]):
        ax.plot(result.fine_xyz_m[j, :, 0], result.fine_xyz_m[j, :, 1], "-", color=COLOURS[j % 4], lw=0.8,
                label=f"UAV{j + 1}")
    th = np.linspace(0, 2 * np.pi, 60)
    for i in range(0, len(t), max(1, len(t) // 6)):
        c = result.orbit_centre_xy_m[i]
        if np.all(np.isfinite(c)):
            ax.plot(c[0] + params.orbit.r_d_m * np.cos(th), c[1] + params.orbit.r_d_m * np.sin(th), "g:", lw=0.8)
    for z in no_fly:
        ax.fill(z.centre_x_m + z.radius_m * np.cos(th), z.centre_y_m + z.radius_m * np.sin(th), color="orange",
                alpha=0.5, label="no-fly zone")
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_title("(a) top view")
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.legend(fontsize=7, loc="best")
    ax = axs[0, 1]
    for j in range(result.states.shape[0]):
        ax.plot(t, result.states[j, :, 2], color=COLOURS[j % 4], label=f"UAV{j + 1} z")
    ax.plot(t, result.orbit_height_m, "g--", label="desired h_d")
    ax.set_title("(b) height over time")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("m")
    ax.legend(fontsize=7)
    for ax, key, lab in ((axs[0, 2], "orbit_distance_m", "(c) orbit distance error |r| - r_d (m)"),
                         (axs[1, 0], "height_m", "(d) height error |z - h_d| (m)")):
        for j in range(result.states.shape[0]):
            ax.plot(t, e[key][j], color=COLOURS[j % 4], label=f"UAV{j + 1}")
        ax.set_title(lab)
        ax.set_xlabel("t (s)")
        ax.legend(fontsize=7)
    ax = axs[1, 1]
    ax.plot(t, np.degrees(params.mission.desired_separation_rad - e["separation_rad"]), "k-")
    ax.axhline(np.degrees(params.mission.desired_separation_rad), color="g", ls="--")
    ax.set_title("(e) phase angle difference (deg)")
    ax.set_xlabel("t (s)")
    ax = axs[1, 2]
    for j in range(vis.shape[0]):
        ax.step(t, vis[j].astype(float) + 0.04 * j, where="post", color=COLOURS[j % 4], label=f"UAV{j + 1}")
    ax.set_yticks([0, 1], ["out", "in"])
    ax.set_title("(f) in / out of communication (exact LOS)")
    ax.set_xlabel("t (s)")
    ax.legend(fontsize=7)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = folder / "fig8.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return [path]
