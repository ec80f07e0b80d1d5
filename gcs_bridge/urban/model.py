"""The urban map: extruded building footprints in the local ENU frame, with a spatial index.

Heights are above the street (z = 0 is ground level; the map is flat-ground). Footprints are
shapely polygons (holes allowed); every ring is oriented so that the building's interior is
on the LEFT of each edge (exteriors counter-clockwise, holes clockwise), which lets the
visibility kernels skip walls that face away from the convoy.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field

import numpy as np
import shapely
from numpy.typing import NDArray
from shapely.geometry import Polygon
from shapely.geometry.polygon import orient

from companion.frames import GeoOrigin

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: side of the square cells of the edge index (m)
INDEX_CELL_M = 16.0


@dataclass(frozen=True, slots=True)
class Building:
    """One extruded footprint: ``polygon`` (local metres) from z = 0 up to ``height_m``."""

    id: str
    height_m: float
    polygon: Polygon


@dataclass(frozen=True, slots=True, eq=False)
class EdgeIndex:
    """All footprint walls as arrays, bucketed into square cells (CSR).

    ``x0, y0, x1, y1`` wall end points (building interior on the left), ``height_m`` the
    wall's building height, ``building`` its building index. ``cell_start``/``cell_edges``:
    the walls whose bounding box touches cell (ix, iy) are
    ``cell_edges[cell_start[k]:cell_start[k+1]]`` with ``k = iy * nx + ix``; ``cell_hmax``
    is the tallest wall per cell. The grid starts at (``gx0``, ``gy0``). ``cx0 .. cheight_m``
    repeat the wall arrays in ``cell_edges`` order (contiguous per cell, tallest first).
    """

    x0: FloatArray
    y0: FloatArray
    x1: FloatArray
    y1: FloatArray
    height_m: FloatArray
    building: IntArray
    gx0: float
    gy0: float
    cell_m: float
    nx: int
    ny: int
    cell_start: IntArray
    cell_edges: IntArray
    cell_hmax: FloatArray
    cx0: FloatArray
    cy0: FloatArray
    cx1: FloatArray
    cy1: FloatArray
    cheight_m: FloatArray


@dataclass(frozen=True, slots=True, eq=False)
class UrbanMap:
    """Buildings, the WGS84 origin of the local frame (if known), bounds and a content hash.

    ``bounds`` = (xmin, ymin, xmax, ymax) of the mapped area (the declared window if the file
    gives one, else the buildings' extent). ``map_hash`` is a SHA-256 of the geometry,
    heights and origin (not of formatting, key order or properties), so orbit tables can
    refuse a different map.
    """

    buildings: tuple[Building, ...]
    origin: GeoOrigin | None
    bounds: tuple[float, float, float, float]
    source: str = "<memory>"
    warnings: tuple[str, ...] = ()
    properties: dict[str, object] = field(default_factory=dict)
    map_hash: str = field(init=False)
    max_height_m: float = field(init=False)
    heights_m: FloatArray = field(init=False, repr=False)
    index: EdgeIndex = field(init=False, repr=False)
    tree: shapely.STRtree = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not self.buildings:
            raise ValueError("an UrbanMap needs at least one building")
        oriented = tuple(
            Building(b.id, float(b.height_m), orient(b.polygon, 1.0)) for b in self.buildings
        )
        object.__setattr__(self, "buildings", oriented)
        heights = np.array([b.height_m for b in oriented], dtype=float)
        object.__setattr__(self, "heights_m", heights)
        object.__setattr__(self, "max_height_m", float(heights.max()))
        object.__setattr__(self, "map_hash", _hash(oriented, self.origin))
        object.__setattr__(self, "index", _build_index(oriented, self.bounds))
        object.__setattr__(self, "tree", shapely.STRtree([b.polygon for b in oriented]))

    @property
    def n_buildings(self) -> int:
        return len(self.buildings)

    def building_at(self, xy: FloatArray) -> IntArray:
        """Index of a building whose footprint contains each (N, 2) point (edges count), or -1."""
        pts = np.atleast_2d(np.asarray(xy, dtype=float))
        out = np.full(len(pts), -1, dtype=np.int64)
        if len(pts) == 0:
            return out
        geoms = shapely.points(pts[:, 0], pts[:, 1])
        pi, bi = self.tree.query(geoms, predicate="intersects")
        # keep the tallest containing building per point
        order = np.argsort(self.heights_m[bi], kind="stable")
        out[pi[order]] = bi[order]
        return out

    def roof_above(self, xy: FloatArray) -> FloatArray:
        """Height of the tallest footprint containing each point (0 where none)."""
        b = self.building_at(xy)
        h = np.zeros(len(b))
        h[b >= 0] = self.heights_m[b[b >= 0]]
        return h

    def with_heights(self, heights_m: FloatArray) -> UrbanMap:
        """The same footprints with other heights (for what-if studies and tests)."""
        hs = np.asarray(heights_m, dtype=float)
        if hs.shape != (self.n_buildings,) or not np.all(np.isfinite(hs)) or np.any(hs < 0):
            raise ValueError("heights must be one finite, non-negative value per building")
        blds = tuple(Building(b.id, float(h), b.polygon) for b, h in zip(self.buildings, hs))
        return UrbanMap(blds, self.origin, self.bounds, self.source, self.warnings, self.properties)

    def contains_xy(self, xy: FloatArray) -> NDArray[np.bool_]:
        """Whether each (N, 2) point lies inside the mapped bounds."""
        p = np.atleast_2d(np.asarray(xy, dtype=float))
        x0, y0, x1, y1 = self.bounds
        return (p[:, 0] >= x0) & (p[:, 0] <= x1) & (p[:, 1] >= y0) & (p[:, 1] <= y1)


def _hash(buildings: tuple[Building, ...], origin: GeoOrigin | None) -> str:
    """SHA-256 over the sorted per-building digests of mm-rounded rings and heights."""
    digests = []
    for b in buildings:
        h = hashlib.sha256(np.int64(round(b.height_m * 1000)).tobytes())
        for ring in (b.polygon.exterior, *b.polygon.interiors):
            c = np.round(np.asarray(ring.coords)[:, :2] * 1000.0).astype(np.int64)
            h.update(np.int64(len(c)).tobytes())
            h.update(c.tobytes())
        digests.append(h.digest())
    digests.sort()
    org = None if origin is None else [origin.lat_deg, origin.lon_deg, origin.alt_m]
    top = hashlib.sha256(json.dumps({"v": 2, "origin": org}).encode())
    for d in digests:
        top.update(d)
    return top.hexdigest()


def _build_index(buildings: tuple[Building, ...], bounds: tuple[float, float, float, float]) -> EdgeIndex:
    xs0, ys0, xs1, ys1, hs, bs = [], [], [], [], [], []
    for i, b in enumerate(buildings):
        for ring in (b.polygon.exterior, *b.polygon.interiors):
            c = np.asarray(ring.coords, dtype=float)
            xs0.append(c[:-1, 0])
            ys0.append(c[:-1, 1])
            xs1.append(c[1:, 0])
            ys1.append(c[1:, 1])
            n = len(c) - 1
            hs.append(np.full(n, b.height_m))
            bs.append(np.full(n, i, dtype=np.int64))
    x0, y0 = np.concatenate(xs0), np.concatenate(ys0)
    x1, y1 = np.concatenate(xs1), np.concatenate(ys1)
    h, bi = np.concatenate(hs), np.concatenate(bs)
    cs = INDEX_CELL_M
    gx0 = min(float(np.minimum(x0, x1).min()), bounds[0]) - cs
    gy0 = min(float(np.minimum(y0, y1).min()), bounds[1]) - cs
    gx1 = max(float(np.maximum(x0, x1).max()), bounds[2]) + cs
    gy1 = max(float(np.maximum(y0, y1).max()), bounds[3]) + cs
    nx = int(np.ceil((gx1 - gx0) / cs))
    ny = int(np.ceil((gy1 - gy0) / cs))
    ix0 = np.floor((np.minimum(x0, x1) - gx0) / cs).astype(np.int64)
    ix1 = np.floor((np.maximum(x0, x1) - gx0) / cs).astype(np.int64)
    iy0 = np.floor((np.minimum(y0, y1) - gy0) / cs).astype(np.int64)
    iy1 = np.floor((np.maximum(y0, y1) - gy0) / cs).astype(np.int64)
    # every (wall, cell) pair of the wall's bounding box, kept where the wall crosses the cell
    nbx, nby = ix1 - ix0 + 1, iy1 - iy0 + 1
    cnt = nbx * nby
    e_rep = np.repeat(np.arange(len(x0)), cnt)
    local = np.arange(int(cnt.sum())) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    cx_ = ix0[e_rep] + local % nbx[e_rep]
    cy_ = iy0[e_rep] + local // nbx[e_rep]
    hit = _segs_hit_boxes(x0[e_rep], y0[e_rep], x1[e_rep], y1[e_rep], gx0 + cx_ * cs, gy0 + cy_ * cs, cs)
    hit |= (nbx[e_rep] == 1) | (nby[e_rep] == 1)  # a one-row/column box: the wall crosses all
    cells_a = (cy_ * nx + cx_)[hit].astype(np.int64)
    items_a = e_rep[hit].astype(np.int64)
    order = np.lexsort((-h[items_a], cells_a))  # by cell, tallest wall first
    cells_a, items_a = cells_a[order], items_a[order]
    counts = np.bincount(cells_a, minlength=nx * ny)
    start = np.zeros(nx * ny + 1, dtype=np.int64)
    np.cumsum(counts, out=start[1:])
    hmax = np.zeros(nx * ny)
    np.maximum.at(hmax, cells_a, h[items_a])
    return EdgeIndex(x0, y0, x1, y1, h, bi, gx0, gy0, cs, nx, ny, start, items_a, hmax,
                     x0[items_a], y0[items_a], x1[items_a], y1[items_a], h[items_a])


def _segs_hit_boxes(
    ax: FloatArray, ay: FloatArray, bx: FloatArray, by: FloatArray, x0: FloatArray, y0: FloatArray, cs: float
) -> NDArray[np.bool_]:
    """Liang-Barsky, vectorised: does segment a-b touch square [x0, x0+cs] x [y0, y0+cs]
    (1 mm slack)?"""
    eps = 1e-3
    t0 = np.zeros(len(ax))
    t1 = np.ones(len(ax))
    ok = np.ones(len(ax), dtype=bool)
    dx, dy = bx - ax, by - ay
    for p, q in (
        (-dx, ax - (x0 - eps)),
        (dx, (x0 + cs + eps) - ax),
        (-dy, ay - (y0 - eps)),
        (dy, (y0 + cs + eps) - ay),
    ):
        zero = p == 0.0
        ok &= ~(zero & (q < 0.0))
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(zero, 0.0, q / np.where(zero, 1.0, p))
        t0 = np.where(~zero & (p < 0.0), np.maximum(t0, t), t0)
        t1 = np.where(~zero & (p > 0.0), np.minimum(t1, t), t1)
    return ok & (t0 <= t1)
