"""Typed, frozen parameters read from TOML files in ``params/``.

Every section of the file maps to one frozen dataclass below; every key is required and an
unknown key is an error that names the file, the section and the key. Numbers must be
finite; the per-field checks in ``_CHECKS`` say what else each must satisfy.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, TypeVar, get_type_hints


class ParamsError(ValueError):
    """A parameter file is unreadable, incomplete or out of range. The message says where."""


@dataclass(frozen=True, slots=True)
class MissionParams:
    name: str
    desired_separation_rad: float


@dataclass(frozen=True, slots=True)
class FeasibleParams:
    r_com_max_m: float
    azimuth_step_deg: float
    convoy_antenna_height_m: float
    height_step_m: float


@dataclass(frozen=True, slots=True)
class OrbitParams:
    r_d_m: float
    eps2_m: float
    h_min_m: float
    h_max_m: float
    centre: str


@dataclass(frozen=True, slots=True)
class TableParams:
    train_step_m: float
    grid_step_m: float
    tile_size_m: float
    tile_overlap_m: float
    height_inflate_std: float
    exact_band_m: float  # > 0: exact orbits within this of a facade (docs/tables.md)
    exact_step_m: float  # the table's step when exact_band_m > 0
    exact_jump_m: float  # > 0: exact orbits also near training-grid orbit jumps above this


@dataclass(frozen=True, slots=True)
class UavParams:
    v0_m_s: float
    v_max_m_s: float
    w_chi_max_rad_s: float
    w_gamma_max_rad_s: float
    tau_v_s: float
    tau_wchi_s: float
    tau_wgamma_s: float
    gamma_max_rad: float


@dataclass(frozen=True, slots=True)
class NmpcParams:
    ts_s: float
    horizon: int
    p_r: float
    p_d: float
    p_h: float
    q_r: float
    q_d: float
    q_h: float
    r_v: float
    r_wchi: float
    r_wgamma: float
    mu_v: float
    mu_wchi: float
    mu_wgamma: float
    mu_c: float
    r_c_m: float
    solver: str
    max_iter: int
    q_circ: float
    wrong_way_s: float
    wrong_way_ratio: float
    climb_preview_s: float
    climb_preview_rate_m_s: float


@dataclass(frozen=True, slots=True)
class EnvelopeParams:
    airspeed_min_m_s: float
    airspeed_max_m_s: float
    bank_max_deg: float
    climb_max_m_s: float
    sink_max_m_s: float


@dataclass(frozen=True, slots=True)
class CompanionParams:
    tick_s: float
    track_predict_s: float
    track_hold_s: float
    pair_timeout_s: float
    mavlink_timeout_s: float
    engage_bank_rate_deg_s: float
    guided_loiter_period_s: float
    guided_loiter_move_m: float
    ardupilot_altitude_lead_s: float
    no_fly_margin_m: float


@dataclass(frozen=True, slots=True)
class Params:
    mission: MissionParams
    feasible: FeasibleParams
    orbit: OrbitParams
    tables: TableParams
    uav: UavParams
    nmpc: NmpcParams
    envelope: EnvelopeParams
    companion: CompanionParams
    source: str = "<defaults>"

    def section_dict(self, *sections: str) -> dict[str, Any]:
        """The named sections (all if none) as plain dicts, for hashing and reports."""
        names = sections or tuple(f.name for f in fields(self) if f.name != "source")
        return {n: dataclasses.asdict(getattr(self, n)) for n in names}

    def hash(self, *sections: str) -> str:
        """SHA-256 of the named sections' values (stable across key order and comments)."""
        blob = json.dumps(self.section_dict(*sections), sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()


_SECTIONS: dict[str, type[Any]] = {
    "mission": MissionParams,
    "feasible": FeasibleParams,
    "orbit": OrbitParams,
    "tables": TableParams,
    "uav": UavParams,
    "nmpc": NmpcParams,
    "envelope": EnvelopeParams,
    "companion": CompanionParams,
}

_positive: Callable[[float], bool] = lambda v: v > 0  # noqa: E731
_non_negative: Callable[[float], bool] = lambda v: v >= 0  # noqa: E731

# (section, key) -> (predicate, what it must be)
_CHECKS: dict[tuple[str, str], tuple[Callable[[Any], bool], str]] = {
    ("mission", "name"): (
        lambda s: bool(s) and all(c.isalnum() or c in "-_" for c in s),
        "a non-empty name of letters, digits, '-' or '_' (it is a Zenoh key chunk)",
    ),
    ("mission", "desired_separation_rad"): (lambda v: 0 <= v <= math.pi, "in [0, pi]"),
    ("orbit", "centre"): (lambda s: s in ("mean", "inscribed"), "'mean' or 'inscribed'"),
    ("nmpc", "solver"): (lambda s: s in ("sqpmethod", "ipopt"), "'sqpmethod' or 'ipopt'"),
    ("nmpc", "horizon"): (lambda n: 1 <= n <= 200, "an integer in [1, 200]"),
    ("nmpc", "max_iter"): (lambda n: 1 <= n <= 1000, "an integer in [1, 1000]"),
    ("envelope", "bank_max_deg"): (lambda v: 0 < v < 80, "in (0, 80) degrees"),
    ("uav", "gamma_max_rad"): (lambda v: 0 < v < 1.2, "in (0, 1.2) rad"),
    ("feasible", "azimuth_step_deg"): (lambda v: 0 < v <= 90, "in (0, 90] degrees"),
    ("feasible", "convoy_antenna_height_m"): (_non_negative, ">= 0"),
    ("orbit", "eps2_m"): (_non_negative, ">= 0"),
    ("orbit", "h_min_m"): (_non_negative, ">= 0"),
    ("tables", "tile_overlap_m"): (_non_negative, ">= 0"),
    ("tables", "height_inflate_std"): (_non_negative, ">= 0"),
    ("tables", "exact_band_m"): (_non_negative, ">= 0 (0 = off)"),
    ("tables", "exact_step_m"): (lambda v: v > 0, "> 0"),
    ("tables", "exact_jump_m"): (_non_negative, ">= 0 (0 = off)"),
    ("nmpc", "p_r"): (_non_negative, ">= 0"),
    ("nmpc", "p_d"): (_non_negative, ">= 0"),
    ("nmpc", "p_h"): (_non_negative, ">= 0"),
    ("nmpc", "q_r"): (_non_negative, ">= 0"),
    ("nmpc", "q_d"): (_non_negative, ">= 0"),
    ("nmpc", "q_h"): (_non_negative, ">= 0"),
    ("nmpc", "r_v"): (_non_negative, ">= 0"),
    ("nmpc", "r_wchi"): (_non_negative, ">= 0"),
    ("nmpc", "r_wgamma"): (_non_negative, ">= 0"),
    ("nmpc", "mu_v"): (_non_negative, ">= 0"),
    ("nmpc", "mu_wchi"): (_non_negative, ">= 0"),
    ("nmpc", "mu_wgamma"): (_non_negative, ">= 0"),
    ("nmpc", "mu_c"): (_non_negative, ">= 0"),
    ("companion", "guided_loiter_period_s"): (_non_negative, ">= 0 (0 = off)"),
    ("companion", "guided_loiter_move_m"): (_non_negative, ">= 0 (0 = on the period only)"),
    ("companion", "ardupilot_altitude_lead_s"): (lambda v: 0 < v <= 10, "in (0, 10] s"),
    ("companion", "no_fly_margin_m"): (lambda v: 0 <= v <= 200, "in [0, 200] m"),
    ("nmpc", "q_circ"): (_non_negative, ">= 0"),
    ("nmpc", "climb_preview_s"): (lambda v: 0 <= v <= 30, "in [0, 30] s (0 = off)"),
}

T = TypeVar("T")


def _coerce(where: str, key: str, typ: Any, value: Any) -> Any:
    if typ is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ParamsError(f"{where}: key '{key}' must be a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ParamsError(f"{where}: key '{key}' must be finite, got {value!r}")
        return value
    if typ is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ParamsError(f"{where}: key '{key}' must be an integer, got {value!r}")
        return value
    if typ is str:
        if not isinstance(value, str):
            raise ParamsError(f"{where}: key '{key}' must be a string, got {value!r}")
        return value
    raise ParamsError(f"{where}: key '{key}' has an unsupported type {typ!r}")  # pragma: no cover


def _section(source: str, name: str, cls: type[T], table: Any) -> T:
    where = f"{source} [{name}]"
    if not isinstance(table, Mapping):
        raise ParamsError(f"{source}: '{name}' must be a table ([{name}]), got {table!r}")
    hints = get_type_hints(cls)
    wanted = [f.name for f in fields(cls)]  # type: ignore[arg-type]
    unknown = sorted(set(table) - set(wanted))
    if unknown:
        raise ParamsError(f"{where}: unknown key '{unknown[0]}' (known: {', '.join(wanted)})")
    missing = [k for k in wanted if k not in table]
    if missing:
        raise ParamsError(f"{where}: missing key '{missing[0]}'")
    values: dict[str, Any] = {}
    for key in wanted:
        value = _coerce(where, key, hints[key], table[key])
        pred, what = _CHECKS.get((name, key), (_positive, "> 0"))
        if not pred(value):
            raise ParamsError(f"{where}: key '{key}' = {value!r} must be {what}")
        values[key] = value
    return cls(**values)


def params_from_mapping(data: Mapping[str, Any], source: str = "<mapping>") -> Params:
    """Validate a parsed TOML document into :class:`Params`."""
    unknown = sorted(set(data) - set(_SECTIONS))
    if unknown:
        raise ParamsError(
            f"{source}: unknown section [{unknown[0]}] (known: {', '.join(_SECTIONS)})"
        )
    missing = [s for s in _SECTIONS if s not in data]
    if missing:
        raise ParamsError(f"{source}: missing section [{missing[0]}]")
    built = {name: _section(source, name, cls, data[name]) for name, cls in _SECTIONS.items()}
    params = Params(source=source, **built)
    _cross_checks(params)
    return params


def _cross_checks(p: Params) -> None:
    src = p.source
    if p.orbit.h_max_m <= p.orbit.h_min_m:
        raise ParamsError(f"{src} [orbit]: h_max_m must be above h_min_m")
    if p.envelope.airspeed_max_m_s <= p.envelope.airspeed_min_m_s:
        raise ParamsError(f"{src} [envelope]: airspeed_max_m_s must be above airspeed_min_m_s")
    if p.uav.v_max_m_s >= p.uav.v0_m_s:
        raise ParamsError(f"{src} [uav]: v_max_m_s must be below v0_m_s (speed stays positive)")
    if p.tables.tile_overlap_m * 2 >= p.tables.tile_size_m:
        raise ParamsError(f"{src} [tables]: tile_overlap_m must be under half of tile_size_m")


def load_params(path: str | Path) -> Params:
    """Read and validate a parameter file. Raises :class:`ParamsError` naming file and key."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise ParamsError(f"{p}: cannot read parameter file ({exc.strerror or exc})") from exc
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ParamsError(f"{p}: not valid TOML ({exc})") from exc
    return params_from_mapping(data, source=str(p))


def default_params_path() -> Path:
    """``params/default.toml`` of the source tree, or the copy shipped in the package."""
    here = Path(__file__).resolve().parent
    for cand in (here.parent / "params" / "default.toml", here / "data" / "default.toml"):
        if cand.is_file():
            return cand
    raise ParamsError("no default parameter file found (params/default.toml)")


def load_default_params() -> Params:
    return load_params(default_params_path())
