"""Convoy routes: timestamped street-level paths in the map's local frame.

A :class:`Route` is a strictly time-ordered polyline ``(t_s, x_m, y_m)`` (local ENU metres
of the map, times in seconds from the route's start). It is read from

- CSV with header ``t_s,x_m,y_m`` (local frame), or ``t_s,lat_deg,lon_deg`` (WGS84,
  converted through the map origin; ``lat``/``lon`` are accepted as column names too);
- GeoJSON with one LineString (a Feature, a FeatureCollection holding one, or a bare
  geometry), played at a given convoy speed. Coordinates are WGS84 ``[lon, lat]`` as RFC 7946
  says, unless the object's ``properties`` say ``"frame": "local"`` (or carry
  ``local_frame``, as the project's map files do), in which case they are local metres.

Validation is strict, because a route feeds the convoy track that the UAVs fly by: an
unparseable row, a non-finite value, times that do not strictly increase, or a leg faster
than a ground vehicle can drive is a :class:`RouteError` naming the file and the row.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.frames import GeoOrigin

FloatArray = NDArray[np.float64]

MAX_CONVOY_SPEED_M_S = 40.0  # 144 km/h: faster than any convoy drives through a city
DEFAULT_CONVOY_SPEED_M_S = 5.0
ROUTES_DIR = Path(__file__).resolve().parent / "data" / "routes"


class RouteError(ValueError):
    """A route file is unreadable or describes an impossible drive; the message says where."""


@dataclass(frozen=True, slots=True, eq=False)
class Route:
    """Times (s from the start) and local positions (m) of a convoy drive."""

    t_s: FloatArray
    x_m: FloatArray
    y_m: FloatArray
    name: str = ""

    def __post_init__(self) -> None:
        check_samples(self.t_s, self.x_m, self.y_m, what=self.name or "route")

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1] - self.t_s[0])

    @property
    def length_m(self) -> float:
        return float(np.sum(np.hypot(np.diff(self.x_m), np.diff(self.y_m))))

    @property
    def xy(self) -> FloatArray:
        return np.column_stack([self.x_m, self.y_m])

    def position_at(self, t_s: float | FloatArray) -> FloatArray:
        """Interpolated (x, y) at route time(s); held at the ends outside the route."""
        t = np.asarray(t_s, dtype=float)
        return np.stack(
            [np.interp(t, self.t_s, self.x_m), np.interp(t, self.t_s, self.y_m)], axis=-1
        )

    def sample(self, step_s: float, t0_s: float | None = None, t1_s: float | None = None) -> FloatArray:
        """(K, 3) rows of (t, x, y) every ``step_s`` from t0 to t1 (default: the whole route)."""
        if not step_s > 0:
            raise ValueError("sample step must be positive")
        a = float(self.t_s[0] if t0_s is None else t0_s)
        b = float(self.t_s[-1] if t1_s is None else t1_s)
        ts = np.arange(a, b + 1e-9, step_s)
        return np.column_stack([ts, self.position_at(ts)])


def check_samples(t: Any, x: Any, y: Any, *, what: str,
                  max_speed_m_s: float = MAX_CONVOY_SPEED_M_S, row0: int = 0) -> None:
    """Raise RouteError unless times strictly increase and no leg exceeds ``max_speed_m_s``.

    ``row0`` is the file row of sample 0, so messages point at the offending line.
    """
    t, x, y = (np.asarray(a, dtype=float) for a in (t, x, y))
    if t.ndim != 1 or t.shape != x.shape or t.shape != y.shape:
        raise RouteError(f"{what}: times and positions must be 1-D arrays of equal length")
    if t.size < 2:
        raise RouteError(f"{what}: a route needs at least 2 points, got {t.size}")
    bad = ~(np.isfinite(t) & np.isfinite(x) & np.isfinite(y))
    if bad.any():
        i = int(np.argmax(bad))
        raise RouteError(f"{what}: row {row0 + i} has a non-finite value")
    dt = np.diff(t)
    if (dt <= 0).any():
        i = int(np.argmax(dt <= 0)) + 1
        raise RouteError(
            f"{what}: times must strictly increase, but row {row0 + i} has t_s={t[i]:g} "
            f"after t_s={t[i - 1]:g}"
        )
    speed = np.hypot(np.diff(x), np.diff(y)) / dt
    if (speed > max_speed_m_s).any():
        i = int(np.argmax(speed > max_speed_m_s)) + 1
        raise RouteError(
            f"{what}: jump of {math.hypot(x[i] - x[i - 1], y[i] - y[i - 1]):.1f} m in "
            f"{dt[i - 1]:g} s at row {row0 + i} ({speed[i - 1]:.1f} m/s; a convoy drives at "
            f"most {max_speed_m_s:g} m/s)"
        )


def default_origin() -> GeoOrigin:
    """The default map's WGS84 origin (for routes given in lat/lon)."""
    try:
        from gcs_bridge.urban import load_default_map
    except ImportError as exc:
        raise RouteError(f"no map module to take the origin from ({exc}); pass one") from None
    origin = load_default_map().origin
    if origin is None:
        raise RouteError("the default map has no WGS84 origin; pass one explicitly")
    return origin


def _origin(origin: GeoOrigin | None) -> GeoOrigin:
    return origin if origin is not None else default_origin()


# --- CSV -----------------------------------------------------------------------------------
_LOCAL = ("t_s", "x_m", "y_m")
_WGS = (("t_s", "lat_deg", "lon_deg"), ("t_s", "lat", "lon"))


def _read_csv(path: Path, origin: GeoOrigin | None, max_speed_m_s: float) -> Route:
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise RouteError(f"{path}: cannot read ({exc})") from None
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise RouteError(f"{path}: empty route file")
    rows = list(csv.reader(lines))
    header = tuple(c.strip().lower() for c in rows[0])
    if set(_LOCAL) <= set(header):
        cols, wgs = _LOCAL, False
    else:
        found = next((c for c in _WGS if set(c) <= set(header)), None)
        if found is None:
            raise RouteError(
                f"{path}: header {','.join(header)!r} must name t_s,x_m,y_m (local metres) "
                "or t_s,lat_deg,lon_deg (WGS84)"
            )
        cols, wgs = found, True
    idx = [header.index(c) for c in cols]
    vals = np.empty((len(rows) - 1, 3))
    for r, row in enumerate(rows[1:]):
        try:
            vals[r] = [float(row[i]) for i in idx]
        except (ValueError, IndexError):
            raise RouteError(
                f"{path}: row {r + 2} ({','.join(row)!r}) is not {len(header)} numbers"
            ) from None
    t = vals[:, 0]
    if wgs:
        lat, lon = vals[:, 1], vals[:, 2]
        if (np.abs(lat) >= 90).any() or (np.abs(lon) > 180).any():
            raise RouteError(f"{path}: latitude/longitude out of range")
        enu = _origin(origin).to_enu(lat, lon, np.full_like(lat, _origin(origin).alt_m))
        x, y = enu[:, 0], enu[:, 1]
    else:
        x, y = vals[:, 1], vals[:, 2]
    check_samples(t, x, y, what=str(path), max_speed_m_s=max_speed_m_s, row0=2)
    return Route(t - t[0], x.copy(), y.copy(), name=path.stem)


# --- GeoJSON -------------------------------------------------------------------------------
def _find_line(obj: Any, path: Path) -> tuple[list[Any], dict[str, Any]]:
    """(coordinates, properties) of the single LineString in a GeoJSON object."""
    if not isinstance(obj, dict):
        raise RouteError(f"{path}: not a GeoJSON object")
    props: dict[str, Any] = dict(obj.get("properties") or {})
    kind = obj.get("type")
    if kind == "FeatureCollection":
        feats = [f for f in obj.get("features") or []
                 if isinstance(f, dict) and (f.get("geometry") or {}).get("type") == "LineString"]
        if len(feats) != 1:
            raise RouteError(f"{path}: expected exactly one LineString feature, found {len(feats)}")
        coords, fprops = _find_line(feats[0], path)
        return coords, {**props, **fprops}
    if kind == "Feature":
        coords, _ = _find_line(obj.get("geometry"), path)
        return coords, props
    if kind == "LineString":
        line = obj.get("coordinates")
        if not isinstance(line, list):
            raise RouteError(f"{path}: LineString has no coordinate list")
        return line, props
    raise RouteError(f"{path}: GeoJSON type {kind!r} is not a LineString (or a Feature of one)")


def _read_geojson(path: Path, speed_m_s: float, origin: GeoOrigin | None,
                  max_speed_m_s: float) -> Route:
    try:
        obj = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RouteError(f"{path}: not readable JSON ({exc})") from None
    coords, props = _find_line(obj, path)
    try:
        pts = np.array([[float(c[0]), float(c[1])] for c in coords], dtype=float)
    except (TypeError, ValueError, IndexError, KeyError):
        raise RouteError(f"{path}: LineString coordinates must be [x, y] number pairs") from None
    if len(pts) < 2:
        raise RouteError(f"{path}: a route needs at least 2 points, got {len(pts)}")
    if not np.isfinite(pts).all():
        raise RouteError(f"{path}: non-finite coordinate")
    local = props.get("frame") == "local" or "local_frame" in props
    if not local:
        if (np.abs(pts[:, 1]) >= 90).any() or (np.abs(pts[:, 0]) > 180).any():
            raise RouteError(
                f"{path}: coordinates are not WGS84 [lon, lat]; if they are local metres, "
                "say so with properties {\"frame\": \"local\"}"
            )
        o = _origin(origin)
        enu = o.to_enu(pts[:, 1], pts[:, 0], np.full(len(pts), o.alt_m))
        pts = enu[:, :2]
    seg = np.hypot(np.diff(pts[:, 0]), np.diff(pts[:, 1]))
    keep = np.concatenate([[True], seg > 1e-6])  # drop repeated vertices
    pts = pts[keep]
    if len(pts) < 2:
        raise RouteError(f"{path}: the LineString has no length")
    t = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(pts[:, 0]), np.diff(pts[:, 1])))])
    t = t / speed_m_s
    check_samples(t, pts[:, 0], pts[:, 1], what=str(path), max_speed_m_s=max_speed_m_s)
    return Route(t, pts[:, 0].copy(), pts[:, 1].copy(), name=path.stem)


# --- public --------------------------------------------------------------------------------
def load_route(
    path: str | Path,
    *,
    speed_m_s: float = DEFAULT_CONVOY_SPEED_M_S,
    origin: GeoOrigin | None = None,
    max_speed_m_s: float = MAX_CONVOY_SPEED_M_S,
) -> Route:
    """Read a CSV or GeoJSON route. ``speed_m_s`` plays an untimed GeoJSON LineString;
    ``origin`` converts WGS84 input (default: the default map's origin)."""
    p = Path(path)
    if not p.is_file():
        raise RouteError(f"route file {p} does not exist")
    if not (math.isfinite(speed_m_s) and 0 < speed_m_s <= max_speed_m_s):
        raise RouteError(f"convoy speed {speed_m_s!r} m/s must be in (0, {max_speed_m_s:g}]")
    suffix = p.suffix.lower()
    if suffix == ".csv":
        return _read_csv(p, origin, max_speed_m_s)
    if suffix in (".geojson", ".json"):
        return _read_geojson(p, speed_m_s, origin, max_speed_m_s)
    raise RouteError(f"{p}: unknown route format {suffix!r} (use .csv or .geojson)")


def builtin_routes() -> list[str]:
    return sorted(f.stem for f in ROUTES_DIR.glob("*.csv")) if ROUTES_DIR.is_dir() else []


def builtin_route(name: str) -> Route:
    """One of the shipped routes, e.g. ``builtin_route("case1")`` (the paper's three cases)."""
    if not name or any(not (c.isalnum() or c in "-_") for c in name):
        raise RouteError(f"route name {name!r} must be letters, digits, '-' or '_'")
    path = ROUTES_DIR / f"{name}.csv"
    if not path.is_file():
        have = ", ".join(builtin_routes()) or "none yet"
        raise RouteError(f"no built-in route {name!r} (available: {have})")
    return load_route(path)
