"""Agreement of the paper-style area with the exact LOS test (used by tests and the bench).

Convoy positions are drawn uniformly over the map's bounds (street positions only: not in a
footprint); around each, test points uniformly in the upper half of the range ball (the
space the area lives in). A disagreement is "near the boundary" when the area's answer
flips somewhere within ``margin_m`` of it (probed on a sphere and a ball of that radius);
the same is checked against the exact test's boundary.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from companion.params import Params

from .feasible import FeasibleArea, exact_visible
from .urban import UrbanMap


@dataclass(frozen=True, slots=True)
class AgreementReport:
    positions: int
    points: int
    disagreements: int
    area_only: int          # area says feasible, exact says not
    exact_only: int         # exact says feasible, area says not
    far_from_area_boundary: int
    far_from_exact_boundary: int
    examples: tuple[tuple[float, ...], ...]  # (convoy x, y, point x, y, z, exact) of far ones

    @property
    def agreement(self) -> float:
        return 1.0 - self.disagreements / max(self.points, 1)


def street_positions(umap: UrbanMap, n: int, rng: np.random.Generator) -> NDArray[np.float64]:
    x0, y0, x1, y1 = umap.bounds
    out = np.empty((0, 2))
    while len(out) < n:
        xy = np.column_stack([rng.uniform(x0, x1, 4 * n), rng.uniform(y0, y1, 4 * n)])
        out = np.vstack([out, xy[umap.building_at(xy) < 0]])
    return out[:n]


def ball_points(centre: NDArray[np.float64], r: float, n: int, rng: np.random.Generator) -> NDArray[np.float64]:
    """Uniform in the upper half of the ball of radius r about ``centre``, above z = 0."""
    pts = np.empty((0, 3))
    while len(pts) < n:
        v = rng.normal(size=(2 * n, 3))
        v /= np.linalg.norm(v, axis=1)[:, None]
        v[:, 2] = np.abs(v[:, 2])
        p = centre + v * r * rng.uniform(0.0, 1.0, (2 * n, 1)) ** (1.0 / 3.0)
        pts = np.vstack([pts, p[p[:, 2] >= 0.0]])
    return pts[:n]


def agreement_study(
    umap: UrbanMap, params: Params, n_positions: int, points_per_position: int,
    seed: int = 0, mode: str = "ray", margin_m: float = 2.0,
) -> AgreementReport:
    rng = np.random.default_rng(seed)
    r = params.feasible.r_com_max_m
    za = params.feasible.convoy_antenna_height_m
    sph = rng.normal(size=(300, 3))
    sph /= np.linalg.norm(sph, axis=1)[:, None]
    probe = np.vstack([sph * margin_m, ball_points(np.zeros(3), margin_m, 300, rng) * [1, 1, 1]])
    probe[300:, 2] *= np.sign(rng.uniform(-1, 1, 300))  # the full ball, not its upper half
    total = dis = a_only = e_only = far_a = far_e = 0
    examples: list[tuple[float, ...]] = []
    for c in street_positions(umap, n_positions, rng):
        cz = np.array([c[0], c[1], za])
        area = FeasibleArea.build(umap, c, params, mode=mode)
        pts = ball_points(cz, r, points_per_position, rng)
        ex = exact_visible(umap, cz, pts, r)
        ap = area.contains(pts)
        bad = np.flatnonzero(ex != ap)
        total += len(pts)
        dis += len(bad)
        a_only += int(np.sum(ap & ~ex))
        e_only += int(np.sum(ex & ~ap))
        for i in bad:
            q = pts[i] + probe
            near_a = bool(np.any(area.contains(q) != ap[i]))
            near_e = bool(np.any(exact_visible(umap, cz, q, r) != ex[i]))
            far_a += not near_a
            far_e += not near_e
            if not near_a and len(examples) < 10:
                examples.append((float(c[0]), float(c[1]), *map(float, pts[i]), float(ex[i])))
    return AgreementReport(n_positions, total, dis, a_only, e_only, far_a, far_e, tuple(examples))
