"""No-fly zones for the board: a small TOML file, validated at the edge.

``relay-companion run --no-fly FILE`` (and ``preflight``) read it; the NMPC is then built with
exactly that many zone slots (each costs solve time: docs/benchmarks.md, "NMPC solve time") and
keeps every planned stage out of every zone (a soft constraint, docs/guidance.md). A zone is a
vertical cylinder: only the horizontal distance counts. Its centre is given either in WGS84
(``lat_deg``, ``lon_deg``) or in the map frame of the orbit table (``x_m`` east, ``y_m``
north of the map origin, metres)::

    [[zone]]
    name = "hospital"      # optional: named in the logs and the operator's messages
    lat_deg = 47.37871
    lon_deg = 8.54162
    radius_m = 20.0

    [[zone]]
    x_m = 275.0
    y_m = 155.0
    radius_m = 20.0

Everything else is refused with the file, the zone and the key named: an unknown key (a typo
must not silently drop a zone), both or neither form of centre, a non-finite number, a radius
outside (0, MAX_RADIUS_M], a centre more than MAX_OFFSET_M from the map origin (a zone in the
wrong frame), more than MAX_ZONES zones, a repeated name.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from companion.frames import GeoOrigin
from companion.guidance import GuidanceError, NoFlyZone

MAX_ZONES = 8  # each is one constraint per stage; 4 cost 0.61 against 0.42 ms (N = 6)
MAX_RADIUS_M = 5000.0
MAX_OFFSET_M = 20000.0  # farther from the map origin than any map the tables are built on
NAME_MAX = 64
KEYS = frozenset({"name", "lat_deg", "lon_deg", "x_m", "y_m", "radius_m"})


class NoFlyError(ValueError):
    """A no-fly zone file that cannot be used as it is."""


@dataclass(frozen=True, slots=True)
class NoFlyZones:
    """The zones of one file, in the map frame, with their names (``zone N`` when unnamed)."""

    path: str
    names: tuple[str, ...]
    zones: tuple[NoFlyZone, ...]

    def grown(self, margin_m: float) -> tuple[NoFlyZone, ...]:
        """What the NMPC keeps out of: each zone's radius + ``margin_m``
        (``[companion] no_fly_margin_m``, the autopilot's tracking error)."""
        return tuple(NoFlyZone(z.centre_x_m, z.centre_y_m, z.radius_m + margin_m)
                     for z in self.zones)

    def plus(self, other: NoFlyZones, prefix: str, path: str) -> NoFlyZones:
        """These zones and ``other``'s, its names prefixed (the GCS's set on a board's file)."""
        return NoFlyZones(path, self.names + tuple(prefix + n for n in other.names),
                          self.zones + other.zones)

    def zone_at(self, x_m: float, y_m: float) -> str | None:
        """The name of the zone (as given, not grown) that (x, y) is inside, or None."""
        return next((n for n, z in zip(self.names, self.zones, strict=True)
                     if math.hypot(x_m - z.centre_x_m, y_m - z.centre_y_m) < z.radius_m), None)

    def describe(self) -> str:
        return "; ".join(f"{n}: ({z.centre_x_m:.0f}, {z.centre_y_m:.0f}) m, r {z.radius_m:g} m"
                         for n, z in zip(self.names, self.zones, strict=True)) or "none"


def _number(where: str, key: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise NoFlyError(f"{where}: {key} must be a number, got {v!r}")
    f = float(v)
    if not math.isfinite(f):
        raise NoFlyError(f"{where}: {key} must be finite, got {v!r}")
    return f


def _zone(where: str, raw: Any, index: int, origin: GeoOrigin | None) -> tuple[str, NoFlyZone]:
    if not isinstance(raw, dict):
        raise NoFlyError(f"{where}: each zone is a table ([[zone]]), got {raw!r}")
    unknown = sorted(set(raw) - KEYS)
    if unknown:
        raise NoFlyError(f"{where}: unknown key(s) {', '.join(unknown)} "
                         f"(known: {', '.join(sorted(KEYS))})")
    name = raw.get("name", f"zone {index + 1}")
    if not isinstance(name, str) or not name.strip() or len(name) > NAME_MAX:
        raise NoFlyError(f"{where}: name must be a non-empty string of at most {NAME_MAX} "
                         f"characters, got {name!r}")
    geo = [k for k in ("lat_deg", "lon_deg") if k in raw]
    local = [k for k in ("x_m", "y_m") if k in raw]
    if geo and local:
        raise NoFlyError(f"{where}: give the centre as lat_deg/lon_deg or as x_m/y_m, not both")
    if len(geo) == 2:
        lat = _number(where, "lat_deg", raw["lat_deg"])
        lon = _number(where, "lon_deg", raw["lon_deg"])
        if not -90.0 <= lat <= 90.0 or not -180.0 <= lon <= 180.0:
            raise NoFlyError(f"{where}: lat_deg/lon_deg ({lat}, {lon}) out of range")
        if origin is None:
            raise NoFlyError(f"{where}: a lat_deg/lon_deg centre needs the map's WGS84 origin, "
                             "and the table carries none (give x_m/y_m, or the origin)")
        enu = origin.to_enu(lat, lon, origin.alt_m)
        x, y = float(enu[0]), float(enu[1])
    elif len(local) == 2:
        x = _number(where, "x_m", raw["x_m"])
        y = _number(where, "y_m", raw["y_m"])
    else:
        have = ", ".join(geo + local) or "neither"
        raise NoFlyError(f"{where}: the centre needs lat_deg and lon_deg, or x_m and y_m "
                         f"(has {have})")
    if "radius_m" not in raw:
        raise NoFlyError(f"{where}: radius_m is missing")
    r = _number(where, "radius_m", raw["radius_m"])
    if not 0.0 < r <= MAX_RADIUS_M:
        raise NoFlyError(f"{where}: radius_m must be in (0, {MAX_RADIUS_M:g}] m, got {r:g}")
    if math.hypot(x, y) > MAX_OFFSET_M:
        raise NoFlyError(f"{where}: centre ({x:.0f}, {y:.0f}) m is {math.hypot(x, y) / 1e3:.1f} "
                         f"km from the map origin (more than {MAX_OFFSET_M / 1e3:g} km: "
                         "the wrong frame or the wrong origin?)")
    try:
        return name, NoFlyZone(centre_x_m=x, centre_y_m=y, radius_m=r)
    except GuidanceError as exc:  # (everything above already holds)
        raise NoFlyError(f"{where}: {exc}") from None


def parse_no_fly(doc: dict[str, Any], origin: GeoOrigin | None,
                 path: str = "<zones>") -> NoFlyZones:
    """The zones of a parsed TOML document (see the module's doc for the format)."""
    unknown = sorted(set(doc) - {"zone"})
    if unknown:
        raise NoFlyError(f"{path}: unknown top-level key(s) {', '.join(unknown)} "
                         "(zones are [[zone]] tables)")
    raw = doc.get("zone", [])
    if not isinstance(raw, list):
        raise NoFlyError(f"{path}: zone must be an array of tables ([[zone]]), got {raw!r}")
    if len(raw) > MAX_ZONES:
        raise NoFlyError(f"{path}: {len(raw)} zones, at most {MAX_ZONES} (each one is a "
                         "constraint per stage of every solve)")
    names: list[str] = []
    zones: list[NoFlyZone] = []
    for i, z in enumerate(raw):
        label = z.get("name") if isinstance(z, dict) else None
        name, zone = _zone(f"{path}: zone {i + 1}" + (f" ({label!r})" if label else ""), z, i,
                           origin)
        if name in names:
            raise NoFlyError(f"{path}: zone {i + 1}: the name {name!r} is used twice")
        names.append(name)
        zones.append(zone)
    return NoFlyZones(path, tuple(names), tuple(zones))


def load_no_fly(path: str | Path, origin: GeoOrigin | None) -> NoFlyZones:
    """Read and validate a zone file; every failure is a NoFlyError naming the file. Without
    an origin only map-frame (x_m/y_m) centres can be placed."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise NoFlyError(f"{p}: cannot read the no-fly zone file ({exc.strerror or exc})") from None
    except UnicodeDecodeError:
        raise NoFlyError(f"{p}: not a UTF-8 text file") from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise NoFlyError(f"{p}: not valid TOML ({exc})") from None
    return parse_no_fly(doc, origin, str(p))


def check_guidance(zones: NoFlyZones, guidance: str) -> None:
    """Zones need the NMPC: LVFG only turns away from them, without look-ahead (it is the
    approach and fallback law, not one to fly a mission round zones; NoFlyError otherwise)."""
    if zones.zones and guidance != "nmpc":
        raise NoFlyError(f"{zones.path}: --guidance {guidance} only turns away from no-fly zones "
                         "(no look-ahead); fly them with --guidance nmpc")


def clearance_m(x_m: float, y_m: float, zones: tuple[NoFlyZone, ...]) -> float | None:
    """The smallest horizontal distance from (x, y) to a zone's edge (< 0: inside), or None."""
    if not zones:
        return None
    return min(math.hypot(x_m - z.centre_x_m, y_m - z.centre_y_m) - z.radius_m for z in zones)


__all__ = ["MAX_ZONES", "NoFlyError", "NoFlyZones", "check_guidance", "clearance_m", "load_no_fly",
           "parse_no_fly"]
