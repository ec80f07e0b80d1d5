"""Small generated maps: a few boxes, or a random Manhattan-style district (for tests,
demos and what-if studies). Local metres, no WGS84 origin unless given."""

from __future__ import annotations

import itertools

import numpy as np
from shapely.geometry import Polygon, box

from companion.frames import GeoOrigin

from .model import Building, UrbanMap


def box_map(
    boxes: list[tuple[float, float, float, float, float]],
    bounds: tuple[float, float, float, float] | None = None,
    origin: GeoOrigin | None = None,
) -> UrbanMap:
    """Map of axis-aligned boxes ``(xmin, ymin, xmax, ymax, height_m)``."""
    blds = tuple(Building(f"b{i}", float(h), box(x0, y0, x1, y1)) for i, (x0, y0, x1, y1, h) in enumerate(boxes))
    if bounds is None:
        xs = [b[0] for b in boxes] + [b[2] for b in boxes]
        ys = [b[1] for b in boxes] + [b[3] for b in boxes]
        bounds = (min(xs), min(ys), max(xs), max(ys))
    return UrbanMap(blds, origin, bounds, "<box_map>")


def polygon_map(polys: list[tuple[Polygon, float]], bounds: tuple[float, float, float, float]) -> UrbanMap:
    blds = tuple(Building(f"p{i}", float(h), poly) for i, (poly, h) in enumerate(polys))
    return UrbanMap(blds, None, bounds, "<polygon_map>")


def empty_map(bounds: tuple[float, float, float, float] = (-500.0, -500.0, 500.0, 500.0)) -> UrbanMap:
    """No obstacle: one 1 cm tall speck far outside ``bounds`` (an UrbanMap needs a building;
    it is lower than any antenna and out of every range)."""
    x = bounds[2] + 10_000.0
    return UrbanMap((Building("speck", 0.01, box(x, x, x + 1.0, x + 1.0)),), None, bounds, "<empty>")


def generated_district(
    seed: int = 0, size_m: float = 600.0, block_m: float = 60.0, street_m: float = 14.0,
    h_range_m: tuple[float, float] = (6.0, 40.0),
) -> UrbanMap:
    """A Manhattan grid: square blocks split into 2-4 buildings of random heights."""
    rng = np.random.default_rng(seed)
    blds: list[Building] = []
    pitch = block_m + street_m
    nb = int(size_m // pitch)
    for i in range(nb):
        for j in range(nb):
            x0, y0 = street_m + i * pitch, street_m + j * pitch
            cuts = int(rng.integers(1, 4))
            xs = np.sort(np.r_[x0, rng.uniform(x0 + 8, x0 + block_m - 8, cuts - 1), x0 + block_m])
            for a, b in itertools.pairwise(xs):
                h = float(rng.uniform(*h_range_m))
                blds.append(Building(f"g{i}_{j}_{len(blds)}", h, box(a, y0, b, y0 + block_m)))
    return UrbanMap(tuple(blds), None, (0.0, 0.0, size_m, size_m), f"<generated seed={seed}>")
