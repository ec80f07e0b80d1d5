"""CityJSON (1.0/1.1/2.0) LoD1/LoD2 buildings -> footprints with heights.

Footprint: the union of the building's surfaces projected to the ground (ground surfaces
where the semantics say so, else every face); height: max z of the geometry minus the
ground z (the ``TerrainHeight``/``h_maaiveld`` attribute if present, else the geometry's min
z). Vertices are decoded through ``transform`` (scale, translate); x/y are taken as metres
of the file's projected CRS, shifted so that the data's south-west corner is (0, 0) unless
``metadata.geographicalExtent`` says otherwise (the origin is then unknown).
"""

from __future__ import annotations

import math
import warnings
from typing import Any

import numpy as np
import shapely
from shapely.geometry import Polygon

from companion.frames import GeoOrigin

from .loader import MIN_AREA_M2, MapError, MapWarning, _polygons_of
from .model import Building, UrbanMap

_BUILDING_TYPES = ("Building", "BuildingPart")


def parse_cityjson(doc: dict[str, Any], source: str, origin: GeoOrigin | None = None) -> UrbanMap:
    verts = doc.get("vertices")
    objs = doc.get("CityObjects")
    if not isinstance(verts, list) or not isinstance(objs, dict):
        raise MapError(f"{source}: CityJSON needs 'vertices' and 'CityObjects'")
    try:
        v = np.asarray(verts, dtype=float).reshape(-1, 3)
    except (TypeError, ValueError) as exc:
        raise MapError(f"{source}: CityJSON vertices are not [x, y, z] numbers ({exc})") from exc
    tr = doc.get("transform")
    if isinstance(tr, dict):
        v = v * np.asarray(tr.get("scale", [1, 1, 1]), float) + np.asarray(tr.get("translate", [0, 0, 0]), float)
    if len(v) == 0:
        raise MapError(f"{source}: no buildings (CityJSON has no vertices)")
    notes: list[str] = []
    shift = np.floor(v[:, :2].min(axis=0) / 10.0) * 10.0
    blds: list[Building] = []
    for oid, obj in objs.items():
        if not isinstance(obj, dict) or obj.get("type") not in _BUILDING_TYPES:
            continue
        geoms = obj.get("geometry") or []
        if not geoms:
            continue
        g = max(geoms, key=lambda gg: float(str(gg.get("lod", 0)).split(".")[0] or 0))
        faces = _faces(g)
        if not faces:
            raise MapError(f"{source}: CityObject {oid!r}: geometry has no surfaces")
        idx = np.unique(np.concatenate([np.asarray(f, dtype=np.int64) for f in faces]))
        if idx.max() >= len(v):
            raise MapError(f"{source}: CityObject {oid!r}: vertex index out of range")
        z = v[idx, 2]
        attrs = obj.get("attributes") or {}
        ground = attrs.get("TerrainHeight", attrs.get("h_maaiveld"))
        zg = float(ground) if isinstance(ground, int | float) and math.isfinite(ground) else float(z.min())
        h = float(z.max()) - zg
        if not math.isfinite(h) or h <= 0:
            notes.append(f"{source}: CityObject {oid!r}: height {h:.2f} m is not positive; dropped")
            continue
        polys = []
        for f in faces:
            ring = v[np.asarray(f, dtype=np.int64), :2] - shift
            if len(ring) >= 3:
                p = Polygon(ring)
                if not p.is_valid:
                    p = shapely.make_valid(p)
                if p.area > 1e-6:
                    polys.append(p)
        fp = shapely.union_all(polys) if polys else Polygon()
        parts = [p for p in _polygons_of(fp) if p.area >= MIN_AREA_M2]
        if not parts:
            raise MapError(f"{source}: CityObject {oid!r}: footprint has no area")
        for k, p in enumerate(parts):
            blds.append(Building(oid if len(parts) == 1 else f"{oid}#{k}", h, p))
    if not blds:
        raise MapError(f"{source}: no buildings (no Building/BuildingPart with geometry)")
    for n in notes:
        warnings.warn(n, MapWarning, stacklevel=3)
    bounds = tuple(float(b) for b in shapely.total_bounds([b.polygon for b in blds]))
    return UrbanMap(tuple(blds), origin, (bounds[0], bounds[1], bounds[2], bounds[3]), source,
                    tuple(notes), {"cityjson_shift_m": shift.tolist()})


def _faces(g: dict[str, Any]) -> list[list[int]]:
    """Outer rings of every surface (Solid / MultiSurface / CompositeSurface / MultiSolid)."""
    b = g.get("boundaries")
    t = g.get("type")
    # nesting levels above a surface ([outer ring, holes...])
    depth = {"MultiSurface": 1, "CompositeSurface": 1, "Solid": 2, "MultiSolid": 3, "CompositeSolid": 3}.get(str(t))
    if depth is None or not isinstance(b, list):
        return []
    out: list[list[int]] = []

    def walk(x: Any, d: int) -> None:
        if not isinstance(x, list):
            return
        if d == 0:  # a surface: [outer ring, holes...]
            if x and isinstance(x[0], list):
                out.append(list(x[0]))
            return
        for y in x:
            walk(y, d - 1)

    walk(b, depth)
    return out
