"""Versioned Zenoh payloads and their key expressions (the shared contract of the design).

Payloads are UTF-8 JSON objects carrying ``schema`` and ``version``. Decoders validate
everything (types, finiteness, sizes, time order) and raise :class:`PayloadError`, whose
``kind`` is a short stable word for counting ("json", "schema", "version", "field", ...):
a bad payload is counted and dropped by the receiver, never trusted.

Times (``stamp_s``, point times) are on the mission time base: simulator time in SITL,
Unix time (GPS-disciplined) in flight.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Any

from companion.no_fly import NoFlyError, NoFlyZones, parse_no_fly

MAX_PAYLOAD_BYTES = 256 * 1024
MAX_POINTS = 2000
MIN_POINT_DT_S = 1e-6  # successive point times at least this far apart
PREFIX = "convoy-relay"

TRACK_SCHEMA = "convoy-relay/convoy-track"
PLAN_SCHEMA = "convoy-relay/uav-plan"
STATUS_SCHEMA = "convoy-relay/uav-status"
SIM_CLOCK_SCHEMA = "convoy-relay/sim-clock"
NO_FLY_SCHEMA = "convoy-relay/no-fly"
SCHEMA_VERSION = 1


class PayloadError(ValueError):
    """A payload failed validation. ``kind`` is a stable word for per-kind counters."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(f"{kind}: {message}")
        self.kind = kind


# --- key expressions -----------------------------------------------------------------------
def _chunk(name: str, what: str) -> str:
    if not name or any(not (c.isalnum() or c in "-_") for c in name):
        raise ValueError(f"{what} {name!r} must be non-empty letters, digits, '-' or '_'")
    return name


def key_track(mission: str) -> str:
    return f"{PREFIX}/{_chunk(mission, 'mission')}/convoy/track"


def key_plan(mission: str, uav_id: str) -> str:
    return f"{PREFIX}/{_chunk(mission, 'mission')}/uav/{_chunk(uav_id, 'uav id')}/plan"


def key_status(mission: str, uav_id: str) -> str:
    return f"{PREFIX}/{_chunk(mission, 'mission')}/uav/{_chunk(uav_id, 'uav id')}/status"


def key_all_status(mission: str) -> str:
    return f"{PREFIX}/{_chunk(mission, 'mission')}/uav/*/status"


def key_alive_uav(mission: str, uav_id: str) -> str:
    return f"{PREFIX}/{_chunk(mission, 'mission')}/alive/uav/{_chunk(uav_id, 'uav id')}"


def key_sim_clock(mission: str) -> str:
    """SITL only: the simulator world publishes its time here (payload: encode_sim_clock)."""
    return f"{PREFIX}/{_chunk(mission, 'mission')}/sim/clock"


def key_alive_gcs(mission: str) -> str:
    return f"{PREFIX}/{_chunk(mission, 'mission')}/alive/gcs"


def key_no_fly(mission: str) -> str:
    """The GCS's no-fly zone set (``relay-gcs no-fly``; payload: encode_no_fly)."""
    return f"{PREFIX}/{_chunk(mission, 'mission')}/gcs/no_fly"


# --- payload types -------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class TrackPoint:
    t_s: float
    x_m: float
    y_m: float


@dataclass(frozen=True, slots=True)
class ConvoyTrackMsg:
    """Recent convoy positions and, when the GCS knows it, the planned future path."""

    seq: int
    stamp_s: float
    recent: tuple[TrackPoint, ...]
    planned: tuple[TrackPoint, ...] = ()
    fix_ok: bool = True
    source: str = ""


@dataclass(frozen=True, slots=True)
class PlanPoint:
    t_s: float
    x_m: float
    y_m: float
    z_m: float


@dataclass(frozen=True, slots=True)
class PlanMsg:
    """A UAV's predicted horizon, for its pair's separation and phase terms."""

    uav_id: str
    seq: int
    stamp_s: float
    points: tuple[PlanPoint, ...]


@dataclass(frozen=True, slots=True)
class StatusMsg:
    """What the operator monitor shows of one companion."""

    uav_id: str
    seq: int
    stamp_s: float
    state: str
    reason: str = ""
    autopilot: str = ""
    mode: str = ""
    position_m: tuple[float, float, float] | None = None
    course_rad: float | None = None
    orbit: tuple[float, float, float, float] | None = None  # centre x, y, height, radius
    in_area: bool | None = None
    leaves_area_in_horizon: bool | None = None
    solve_ms: float | None = None
    counters: dict[str, int] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class NoFlyMsg:
    """The GCS's whole set of no-fly zones, in the map frame (an empty set lifts them all).

    ``stamp_s`` is the Unix time the set was made and ``seq`` counts the sets of one
    publisher: a receiver keeps the set with the largest (stamp_s, seq), so a repeated or
    late set changes nothing and a restarted publisher's first set wins.
    """

    seq: int
    stamp_s: float
    zones: NoFlyZones


# --- validation helpers --------------------------------------------------------------------
def _load(payload: bytes | bytearray | memoryview | str, schema: str) -> dict[str, Any]:
    if isinstance(payload, str):
        payload = payload.encode("utf-8")
    raw = bytes(payload)
    if len(raw) > MAX_PAYLOAD_BYTES:
        raise PayloadError("size", f"payload of {len(raw)} bytes exceeds {MAX_PAYLOAD_BYTES}")
    try:
        obj = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise PayloadError("json", f"not UTF-8 JSON ({exc.__class__.__name__})") from None
    if not isinstance(obj, dict):
        raise PayloadError("json", "payload is not a JSON object")
    if obj.get("schema") != schema:
        raise PayloadError("schema", f"expected schema {schema!r}, got {obj.get('schema')!r}")
    if obj.get("version") != SCHEMA_VERSION:
        raise PayloadError(
            "version", f"{schema} version {obj.get('version')!r} (this build reads {SCHEMA_VERSION})"
        )
    return obj


def _num(obj: dict[str, Any], key: str, *, optional: bool = False) -> float | None:
    v = obj.get(key)
    if v is None and optional:
        return None
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise PayloadError("field", f"'{key}' must be a finite number, got {v!r}")
    return float(v)


def _int(obj: dict[str, Any], key: str) -> int:
    v = obj.get(key)
    if isinstance(v, bool) or not isinstance(v, int) or not (0 <= v < 2**63):
        raise PayloadError("field", f"'{key}' must be a non-negative integer, got {v!r}")
    return v


def _str(obj: dict[str, Any], key: str, *, optional: bool = False, max_len: int = 200) -> str:
    v = obj.get(key, "" if optional else None)
    if not isinstance(v, str) or len(v) > max_len:
        raise PayloadError("field", f"'{key}' must be a string of at most {max_len} characters")
    return v


def _bool(obj: dict[str, Any], key: str, *, optional: bool = False) -> bool | None:
    v = obj.get(key)
    if v is None and optional:
        return None
    if not isinstance(v, bool):
        raise PayloadError("field", f"'{key}' must be true or false, got {v!r}")
    return v


def _rows(obj: dict[str, Any], key: str, width: int, *, allow_empty: bool) -> list[list[float]]:
    v = obj.get(key, [] if allow_empty else None)
    if not isinstance(v, list):
        raise PayloadError("field", f"'{key}' must be a list of [{width} numbers]")
    if not v and not allow_empty:
        raise PayloadError("field", f"'{key}' must not be empty")
    if len(v) > MAX_POINTS:
        raise PayloadError("size", f"'{key}' has {len(v)} points (at most {MAX_POINTS})")
    out: list[list[float]] = []
    last_t = -math.inf
    for i, row in enumerate(v):
        if not isinstance(row, list) or len(row) != width:
            raise PayloadError("field", f"'{key}'[{i}] must be a list of {width} numbers")
        vals: list[float] = []
        for x in row:
            if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x):
                raise PayloadError("field", f"'{key}'[{i}] has a non-finite or non-number value")
            if abs(x) > 1e10:
                raise PayloadError("field", f"'{key}'[{i}] has an absurd value {x!r}")
            vals.append(float(x))
        if not vals[0] >= last_t + MIN_POINT_DT_S:  # 1e-323 s apart would make slopes infinite
            raise PayloadError("time", f"'{key}' times must increase by at least "
                               f"{MIN_POINT_DT_S} s (at index {i})")
        last_t = vals[0]
        out.append(vals)
    return out


def _dump(obj: dict[str, Any]) -> bytes:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode("utf-8")


# --- convoy track --------------------------------------------------------------------------
def encode_track(msg: ConvoyTrackMsg) -> bytes:
    return _dump(
        {
            "schema": TRACK_SCHEMA,
            "version": SCHEMA_VERSION,
            "seq": msg.seq,
            "stamp_s": msg.stamp_s,
            "recent": [[p.t_s, p.x_m, p.y_m] for p in msg.recent],
            "planned": [[p.t_s, p.x_m, p.y_m] for p in msg.planned],
            "fix_ok": msg.fix_ok,
            "source": msg.source,
        }
    )


def decode_track(payload: bytes | bytearray | memoryview | str) -> ConvoyTrackMsg:
    obj = _load(payload, TRACK_SCHEMA)
    recent = _rows(obj, "recent", 3, allow_empty=False)
    planned = _rows(obj, "planned", 3, allow_empty=True)
    if planned and planned[0][0] < recent[-1][0]:
        raise PayloadError("time", "'planned' starts before the last 'recent' point")
    fix_ok = _bool(obj, "fix_ok", optional=True)
    return ConvoyTrackMsg(
        seq=_int(obj, "seq"),
        stamp_s=float(_num(obj, "stamp_s") or 0.0),
        recent=tuple(TrackPoint(*r) for r in recent),
        planned=tuple(TrackPoint(*r) for r in planned),
        fix_ok=True if fix_ok is None else fix_ok,
        source=_str(obj, "source", optional=True),
    )


# --- plan ----------------------------------------------------------------------------------
def encode_plan(msg: PlanMsg) -> bytes:
    return _dump(
        {
            "schema": PLAN_SCHEMA,
            "version": SCHEMA_VERSION,
            "uav_id": msg.uav_id,
            "seq": msg.seq,
            "stamp_s": msg.stamp_s,
            "points": [[p.t_s, p.x_m, p.y_m, p.z_m] for p in msg.points],
        }
    )


def decode_plan(payload: bytes | bytearray | memoryview | str) -> PlanMsg:
    obj = _load(payload, PLAN_SCHEMA)
    uav_id = _str(obj, "uav_id", max_len=64)
    try:
        _chunk(uav_id, "uav id")
    except ValueError as exc:
        raise PayloadError("field", str(exc)) from None
    pts = _rows(obj, "points", 4, allow_empty=False)
    return PlanMsg(
        uav_id=uav_id,
        seq=_int(obj, "seq"),
        stamp_s=float(_num(obj, "stamp_s") or 0.0),
        points=tuple(PlanPoint(*r) for r in pts),
    )


# --- status --------------------------------------------------------------------------------
STATES = ("starting", "waiting", "engaged", "degraded", "holding", "released", "stopped")


def encode_status(msg: StatusMsg) -> bytes:
    return _dump(
        {
            "schema": STATUS_SCHEMA,
            "version": SCHEMA_VERSION,
            "uav_id": msg.uav_id,
            "seq": msg.seq,
            "stamp_s": msg.stamp_s,
            "state": msg.state,
            "reason": msg.reason,
            "autopilot": msg.autopilot,
            "mode": msg.mode,
            "position_m": list(msg.position_m) if msg.position_m is not None else None,
            "course_rad": msg.course_rad,
            "orbit": list(msg.orbit) if msg.orbit is not None else None,
            "in_area": msg.in_area,
            "leaves_area_in_horizon": msg.leaves_area_in_horizon,
            "solve_ms": msg.solve_ms,
            "counters": dict(msg.counters),
        }
    )


def _vec(obj: dict[str, Any], key: str, n: int) -> tuple[float, ...] | None:
    v = obj.get(key)
    if v is None:
        return None
    if not isinstance(v, list) or len(v) != n:
        raise PayloadError("field", f"'{key}' must be null or a list of {n} numbers")
    for x in v:
        if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x):
            raise PayloadError("field", f"'{key}' has a non-finite or non-number value")
    return tuple(float(x) for x in v)


def decode_status(payload: bytes | bytearray | memoryview | str) -> StatusMsg:
    obj = _load(payload, STATUS_SCHEMA)
    state = _str(obj, "state", max_len=32)
    if state not in STATES:
        raise PayloadError("field", f"'state' {state!r} is not one of {', '.join(STATES)}")
    counters = obj.get("counters", {})
    if not isinstance(counters, dict) or len(counters) > 64:
        raise PayloadError("field", "'counters' must be an object of at most 64 integers")
    for k, v in counters.items():
        if not isinstance(k, str) or isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise PayloadError("field", "'counters' values must be non-negative integers")
    pos = _vec(obj, "position_m", 3)
    orbit = _vec(obj, "orbit", 4)
    uav_id = _str(obj, "uav_id", max_len=64)
    try:
        _chunk(uav_id, "uav id")
    except ValueError as exc:
        raise PayloadError("field", str(exc)) from None
    return StatusMsg(
        uav_id=uav_id,
        seq=_int(obj, "seq"),
        stamp_s=float(_num(obj, "stamp_s") or 0.0),
        state=state,
        reason=_str(obj, "reason", optional=True, max_len=500),
        autopilot=_str(obj, "autopilot", optional=True, max_len=32),
        mode=_str(obj, "mode", optional=True, max_len=32),
        position_m=(pos[0], pos[1], pos[2]) if pos is not None else None,
        course_rad=_num(obj, "course_rad", optional=True),
        orbit=(orbit[0], orbit[1], orbit[2], orbit[3]) if orbit is not None else None,
        in_area=_bool(obj, "in_area", optional=True),
        leaves_area_in_horizon=_bool(obj, "leaves_area_in_horizon", optional=True),
        solve_ms=_num(obj, "solve_ms", optional=True),
        counters=dict(counters),
    )


# --- no-fly zones (GCS -> companions, monitor) -------------------------------------------
def encode_no_fly(msg: NoFlyMsg) -> bytes:
    return _dump(
        {
            "schema": NO_FLY_SCHEMA,
            "version": SCHEMA_VERSION,
            "seq": msg.seq,
            "stamp_s": msg.stamp_s,
            "zones": [{"name": n, "x_m": z.centre_x_m, "y_m": z.centre_y_m, "radius_m": z.radius_m}
                      for n, z in zip(msg.zones.names, msg.zones.zones, strict=True)],
        }
    )


def decode_no_fly(payload: bytes | bytearray | memoryview | str) -> NoFlyMsg:
    """A zone set, validated exactly as a board's zone file (companion.no_fly: radius,
    distance from the map origin, count, unique names, no unknown keys), map frame only."""
    obj = _load(payload, NO_FLY_SCHEMA)
    unknown = sorted(set(obj) - {"schema", "version", "seq", "stamp_s", "zones"})
    if unknown:
        raise PayloadError("field", f"unknown key(s) {', '.join(unknown)}")
    seq = _int(obj, "seq")
    stamp = float(_num(obj, "stamp_s") or 0.0)
    raw = obj.get("zones")
    if not isinstance(raw, list):
        raise PayloadError("field", "'zones' must be a list of zones")
    for i, z in enumerate(raw):
        if isinstance(z, dict) and ("lat_deg" in z or "lon_deg" in z):
            raise PayloadError("zone", f"zone {i + 1}: the GCS sends map-frame x_m/y_m centres only")
    try:
        zones = parse_no_fly({"zone": raw}, None, f"GCS zone set {seq}")
    except NoFlyError as exc:
        raise PayloadError("zone", str(exc)) from None
    return NoFlyMsg(seq=seq, stamp_s=stamp, zones=zones)


# --- simulator clock (SITL only) -----------------------------------------------------------
def encode_sim_clock(t_s: float) -> bytes:
    return _dump({"schema": SIM_CLOCK_SCHEMA, "version": SCHEMA_VERSION, "t_s": t_s})


def decode_sim_clock(payload: bytes | bytearray | memoryview | str) -> float:
    return float(_num(_load(payload, SIM_CLOCK_SCHEMA), "t_s") or 0.0)
