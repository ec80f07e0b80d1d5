"""Read building footprints with heights from GeoJSON (and CityJSON), validate and repair.

GeoJSON: a FeatureCollection (or one Feature) of Polygon / MultiPolygon features (holes
allowed) with a numeric ``height_m`` property (metres above the street). Coordinates are

- local metres (x east, y north) when the collection's ``properties`` say
  ``"frame": "local"`` or carry ``local_frame`` (the project's own map files do), or when
  a legacy ``crs`` member names a projected CRS;
- WGS84 ``[lon, lat]`` otherwise (RFC 7946), projected to the local ENU frame about the
  origin stated in ``properties`` (``origin: {lat_deg, lon_deg[, alt_m]}`` or
  ``origin_lonlat_WGS84: [lon, lat]``), the ``origin`` argument, or else the south-west
  corner of the data (with a warning).

A file that declares metres but whose coordinates look like degrees (or the reverse) is
refused: a geographic CRS read as metres would put every building within a metre.
Every rejection is a :class:`MapError` naming the file, the feature and why; repairable
geometry (unclosed rings, self-intersections, duplicate points) is repaired with a warning.
"""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from shapely.geometry import MultiPolygon, Polygon
from shapely.validation import explain_validity, make_valid

from companion.frames import GeoOrigin

from .model import Building, UrbanMap

#: smallest footprint kept (m^2); smaller (after repair) is an error
MIN_AREA_M2 = 0.05


class MapError(ValueError):
    """A map file is unreadable or invalid. The message names the file, the feature and why."""


class MapWarning(UserWarning):
    """A map feature was repaired or dropped; the message says which and how."""


_GEOGRAPHIC_CRS = ("crs84", "epsg:4326", "epsg::4326", "4326", "wgs84", "wgs 84")


def default_map_path() -> Path:
    """The embedded default map (Rotterdam Delfshaven, real LoD2 data; see its README)."""
    return Path(__file__).resolve().parent.parent / "data" / "maps" / "rotterdam_delfshaven.geojson"


def load_default_map() -> UrbanMap:
    return load_map(default_map_path())


def load_map(path: str | Path, origin: GeoOrigin | None = None) -> UrbanMap:
    """Load a GeoJSON (``.geojson``/``.json``) or CityJSON (``"type": "CityJSON"``) map."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise MapError(f"{p}: cannot read map file ({exc.strerror or exc})") from exc
    if not raw.strip():
        raise MapError(f"{p}: the map file is empty")
    try:
        doc = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise MapError(f"{p}: not valid JSON ({exc})") from exc
    if not isinstance(doc, dict):
        raise MapError(f"{p}: expected a GeoJSON object, got {type(doc).__name__}")
    if doc.get("type") == "CityJSON":
        from .cityjson import parse_cityjson

        return parse_cityjson(doc, str(p), origin)
    return parse_geojson(doc, str(p), origin)


def parse_geojson(doc: dict[str, Any], source: str, origin: GeoOrigin | None = None) -> UrbanMap:
    kind = doc.get("type")
    if kind == "FeatureCollection":
        feats = doc.get("features")
        if not isinstance(feats, list):
            raise MapError(f"{source}: 'features' must be a list")
    elif kind == "Feature":
        feats = [doc]
    else:
        raise MapError(
            f"{source}: expected a GeoJSON FeatureCollection or Feature, got type {kind!r}"
        )
    if not feats:
        raise MapError(f"{source}: no buildings (the FeatureCollection has no features)")
    props = doc.get("properties") if isinstance(doc.get("properties"), dict) else {}
    assert isinstance(props, dict)
    local = _declares_local(doc, props, source)
    notes: list[str] = []
    raw: list[tuple[str, float, list[Any]]] = []
    for i, f in enumerate(feats):
        raw.append(_read_feature(source, i, f))
    coords_all = np.concatenate(
        [np.asarray(r, dtype=float)[:, :2] for _, _, polys in raw for poly in polys for r in poly]
    )
    _check_units(source, local, coords_all, raw)
    if local:
        org = origin or _origin_from_props(props, source)
        project = None
    else:
        org = origin or _origin_from_props(props, source)
        if org is None:
            lon0, lat0 = float(coords_all[:, 0].min()), float(coords_all[:, 1].min())
            org = GeoOrigin(lat0, lon0)
            notes.append(
                f"{source}: no origin stated; using the south-west corner of the data "
                f"(lat {lat0:.7f}, lon {lon0:.7f}) as the local frame's origin"
            )
        project = org
    buildings: list[Building] = []
    for fid, height, polys in raw:
        parts = _to_polygons(source, fid, polys, project, notes)
        if height == 0.0:
            notes.append(f"{source}: feature {fid}: height_m is 0, not an obstacle; dropped")
            continue
        for k, part in enumerate(parts):
            buildings.append(Building(fid if len(parts) == 1 else f"{fid}#{k}", height, part))
    if not buildings:
        raise MapError(f"{source}: no buildings left after validation")
    bounds = _bounds(props, buildings, local)
    for n in notes:
        warnings.warn(n, MapWarning, stacklevel=3)
    return UrbanMap(tuple(buildings), org, bounds, source, tuple(notes), dict(props))


def _declares_local(doc: dict[str, Any], props: dict[str, Any], source: str) -> bool:
    crs = doc.get("crs")
    if crs is not None:
        name = json.dumps(crs).lower()
        return not any(g in name for g in _GEOGRAPHIC_CRS)
    frame = str(props.get("frame", "")).lower()
    if frame in ("local", "local_m", "local_enu", "enu"):
        return True
    if frame in ("wgs84", "lonlat", "geographic"):
        return False
    if frame:
        raise MapError(f"{source}: unknown 'frame' {props.get('frame')!r} (use 'local' or 'wgs84')")
    return "local_frame" in props


def _fid(i: int, f: Any) -> str:
    if isinstance(f, dict):
        pid = f.get("id")
        if pid is None and isinstance(f.get("properties"), dict):
            pid = f["properties"].get("id")
        if pid is not None:
            return f"{i} (id {pid!r})"
    return str(i)


def _read_feature(source: str, i: int, f: Any) -> tuple[str, float, list[Any]]:
    fid = _fid(i, f)
    where = f"{source}: feature {fid}"
    if not isinstance(f, dict) or f.get("type") != "Feature":
        raise MapError(f"{where}: not a GeoJSON Feature")
    props = f.get("properties")
    if not isinstance(props, dict) or "height_m" not in props:
        raise MapError(f"{where}: missing 'height_m' property (building height above street, m)")
    h = props["height_m"]
    if isinstance(h, bool) or not isinstance(h, int | float):
        raise MapError(f"{where}: height_m must be a number, got {h!r}")
    h = float(h)
    if math.isnan(h):
        raise MapError(f"{where}: height_m is NaN")
    if not math.isfinite(h):
        raise MapError(f"{where}: height_m is not finite ({h})")
    if h < 0:
        raise MapError(f"{where}: height_m is negative ({h} m)")
    g = f.get("geometry")
    if not isinstance(g, dict):
        raise MapError(f"{where}: has no geometry")
    gt = g.get("type")
    c = g.get("coordinates")
    polys: list[Any] | None
    if gt == "Polygon":
        polys = [c]
    elif gt == "MultiPolygon":
        polys = c if isinstance(c, list) else None
    else:
        raise MapError(f"{where}: geometry type {gt!r} is not a footprint (Polygon or MultiPolygon)")
    if not polys or not isinstance(polys, list):
        raise MapError(f"{where}: empty {gt} coordinates")
    for poly in polys:
        if not isinstance(poly, list) or not poly:
            raise MapError(f"{where}: empty polygon in {gt}")
        for ring in poly:
            try:
                a = np.asarray(ring, dtype=float)
            except (TypeError, ValueError) as exc:
                raise MapError(f"{where}: coordinates are not numbers ({exc})") from exc
            if a.ndim != 2 or a.shape[1] < 2 or len(a) == 0:
                raise MapError(f"{where}: a ring is not a list of [x, y] positions")
            if not np.all(np.isfinite(a)):
                raise MapError(f"{where}: a coordinate is NaN or infinite")
    return fid, h, polys


def _check_units(source: str, local: bool, xy: np.ndarray, raw: list[tuple[str, float, list[Any]]]) -> None:
    span = np.ptp(xy, axis=0)
    in_deg_range = bool(np.all(np.abs(xy[:, 0]) <= 180) and np.all(np.abs(xy[:, 1]) <= 90))
    if local:
        # metres declared: a whole district inside 0.5 x 0.5 "metres" of lon/lat-looking values
        # is a geographic CRS given as metres
        if in_deg_range and float(span.max()) < 0.5 and len(raw) >= 1:
            raise MapError(
                f"{source}: the file declares local metres but its coordinates look like "
                f"degrees (all within lon/lat range, whole map spans {span[0]:.5f} x "
                f"{span[1]:.5f} units): a geographic CRS given as metres? Remove the "
                f"'frame'/'local_frame'/'crs' declaration to read it as WGS84 lon/lat"
            )
    else:
        if not in_deg_range:
            bad = np.argmax((np.abs(xy[:, 0]) > 180) | (np.abs(xy[:, 1]) > 90))
            raise MapError(
                f"{source}: coordinates are read as WGS84 lon/lat but {xy[bad].tolist()} is "
                f"outside [-180, 180] x [-90, 90]: local metres without a declaration? Add "
                f"\"frame\": \"local\" to the collection's properties"
            )
        if float(span.max()) > 5.0:
            raise MapError(
                f"{source}: coordinates are read as WGS84 lon/lat but the map spans "
                f"{span[0]:.1f} x {span[1]:.1f} degrees; a district map this size is "
                f"almost certainly metres: add \"frame\": \"local\" to the properties"
            )


def _origin_from_props(props: dict[str, Any], source: str) -> GeoOrigin | None:
    try:
        o = props.get("origin")
        if isinstance(o, dict):
            return GeoOrigin(float(o["lat_deg"]), float(o["lon_deg"]), float(o.get("alt_m", 0.0)))
        ll = props.get("origin_lonlat_WGS84")
        if isinstance(ll, list | tuple) and len(ll) >= 2:
            return GeoOrigin(float(ll[1]), float(ll[0]))
    except (KeyError, TypeError, ValueError) as exc:
        raise MapError(f"{source}: the stated origin is not valid ({exc})") from exc
    return None


def _to_polygons(
    source: str, fid: str, polys: list[Any], project: GeoOrigin | None, notes: list[str]
) -> list[Polygon]:
    where = f"{source}: feature {fid}"
    parts: list[Polygon] = []
    for poly in polys:
        rings = []
        for k, ring in enumerate(poly):
            a = np.asarray(ring, dtype=float)[:, :2]
            if project is not None:
                enu = project.to_enu(a[:, 1], a[:, 0], np.zeros(len(a)))
                a = enu[:, :2]
            if len(a) >= 2 and not np.array_equal(a[0], a[-1]):
                notes.append(f"{where}: ring {k} was not closed; closed it")
                a = np.vstack([a, a[:1]])
            distinct = set(map(tuple, np.round(a, 6).tolist()))
            if len(distinct) < 3:
                raise MapError(f"{where}: ring {k} has fewer than 3 distinct points (not a polygon)")
            rings.append(a)
        try:
            parts.append(Polygon(rings[0], rings[1:]))
        except (ValueError, shapely.errors.GEOSException) as exc:
            raise MapError(f"{where}: invalid polygon ({exc})") from exc
    geom: Any = parts[0] if len(parts) == 1 else MultiPolygon(parts)
    if not geom.is_valid:
        why = explain_validity(geom)
        fixed = make_valid(geom)
        polys_fixed = _polygons_of(fixed)
        area = sum(p.area for p in polys_fixed)
        if area < MIN_AREA_M2:
            raise MapError(f"{where}: invalid polygon ({why}) that cannot be repaired (no area left)")
        notes.append(f"{where}: invalid polygon ({why}); repaired (area {area:.1f} m^2)")
        geom = polys_fixed[0] if len(polys_fixed) == 1 else MultiPolygon(polys_fixed)
    if geom.area < MIN_AREA_M2:
        raise MapError(f"{where}: footprint area {geom.area:.3g} m^2 is degenerate (zero area)")
    return [p for p in _polygons_of(geom) if p.area >= MIN_AREA_M2 * 0.01]


def _polygons_of(g: Any) -> list[Polygon]:
    if isinstance(g, Polygon):
        return [g] if not g.is_empty else []
    if hasattr(g, "geoms"):
        out: list[Polygon] = []
        for sub in g.geoms:
            out += _polygons_of(sub)
        return out
    return []


def _bounds(props: dict[str, Any], buildings: list[Building], local: bool) -> tuple[float, float, float, float]:
    win = props.get("window_local") if local else None
    if isinstance(win, list) and len(win) == 4:
        try:
            b = tuple(float(v) for v in win)
            if b[2] > b[0] and b[3] > b[1]:
                return (b[0], b[1], b[2], b[3])
        except (TypeError, ValueError):
            pass
    x0, y0, x1, y1 = shapely.total_bounds([b.polygon for b in buildings])
    return (float(x0), float(y0), float(x1), float(y1))
