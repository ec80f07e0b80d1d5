"""Why each out-of-communication sample is out: one cause per (UAV, sample), from
counterfactual exact LOS + range tests at that sample.

For a sample at which a UAV is outside the true communication-feasible area, take the orbit
the UAVs were *told* to fly at the true convoy position (the table's in a table run; the
exact one otherwise), with centre C, height h and radius r_d, and the UAV at (x, y, z) at
phase phi about C. P is the point of that orbit at phi (C + r_d (cos phi, sin phi)).

- ``table``: P at height h is not visible from the convoy either: the orbit itself is out of
  communication at this phase and convoy position (an orbit-table error, not tracking);
  ``ring_visible`` says how much of the whole orbit circle is in communication;
- ``prediction``: P at h is visible, but the companion's predicted convoy was more than
  ``pred_err_m`` off the true one and the orbit it was flying to in the tick in force
  (``orbit0`` of its tick log) is not visible at phi: it was aiming at the wrong orbit
  (needs tick logs);
- ``climb_lag`` (z < h) / ``too_high`` (z > h): the UAV at its own (x, y) but at height h
  would be visible: the height error alone makes it out;
- ``horizontal``: the UAV at its own height but at P would be visible: the radial error
  alone (``dr_m`` > 0 outside the orbit, < 0 inside);
- ``height_and_horizontal``: only both corrections together bring it back;
- ``sample_mismatch``: the UAV at its sampled position *is* in communication by the same
  test: the out flag came from another sample of the truth (a metric artefact);
- ``no_orbit``: no flown orbit at that convoy position.

Flags on a sample (any number): ``stale_track`` (the companion's convoy track older than
``stale_track_s`` in the tick in force), ``late_tick`` (that tick came more than 1.5 tick
periods after the one before), ``prediction_error`` (the companion's predicted convoy more
than ``pred_err_m`` from the true one at the tick time), ``marginal`` (moving the UAV by
``marginal_m`` along one axis brings it back: a sample at the edge, where the sampling
instant decides), ``not_commanding`` (no guidance command in force: waiting, released),
``beyond_climb_limit`` (an ideal UAV that had followed the flown orbit height at the
envelope's climb/sink limits, without anticipation, would be out too: the orbit height moved
faster than any UAV can climb, so the sample is the orbit profile's, not the tracker's).

:func:`climb_response` says how much of the climb the companion asked for the aircraft
actually flew (least-squares gain of the true vertical speed over the tick against the
asked one): about 1 for the kinematic model, and the figure that exposes an autopilot
altitude interface that climbs slower than it is told.

Pure numpy plus the exact test of :mod:`gcs_bridge.feasible`; used by :mod:`sim.report`
(SITL) and by ``python -m sim.diagnose`` (kinematic runs and SITL report folders).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.model import IGAMMA, IV, IX, IY, IZ
from companion.params import Params
from sim.kinematic import SimResult

CAUSES = ("table", "prediction", "climb_lag", "too_high", "horizontal",
          "height_and_horizontal", "no_orbit", "sample_mismatch")
CAUSE_LABELS = {
    "table": "table orbit itself out of comm.",
    "prediction": "companion aimed at an orbit from a wrong convoy prediction",
    "climb_lag": "UAV below the orbit height (climb lag)",
    "too_high": "UAV above the orbit height",
    "horizontal": "UAV off the orbit horizontally",
    "height_and_horizontal": "height and horizontal error together",
    "no_orbit": "no orbit at the convoy position",
    "sample_mismatch": "in comm. at the sampled position (metric artefact)",
}
FloatArray = NDArray[np.float64]
Visible = Callable[[FloatArray, FloatArray], NDArray[np.bool_]]  # (convoy (3,), pts (N, 3))


@dataclass(frozen=True, slots=True)
class OutSample:
    """One out-of-communication sample of one UAV and why."""

    uav: int  # 0-based
    t_s: float
    cause: str
    dz_m: float  # UAV height - orbit height (negative: below)
    dr_m: float  # UAV distance from the orbit centre - r_d (positive: outside)
    climb_m_s: float  # the UAV's true vertical speed
    ring_visible: float  # fraction of the flown orbit's circle in communication
    table_minus_exact_height_m: float | None = None  # flown (table) orbit vs the exact one
    climb_cmd_m_s: float | None = None  # the climb the companion asked for (tick in force)
    convoy_pred_err_m: float | None = None
    track_age_s: float | None = None
    tick_phase_s: float | None = None  # sample time - time of the tick in force
    flags: tuple[str, ...] = field(default_factory=tuple)


def _exact(umap: Any, r_com_m: float) -> Visible:
    from gcs_bridge.feasible import exact_visible

    def vis(convoy: FloatArray, pts: FloatArray) -> NDArray[np.bool_]:
        return np.asarray(exact_visible(umap, convoy, pts, r_com_m), dtype=bool)

    return vis


def _tick_at(times: FloatArray, t: float) -> int:
    """Index of the last tick at or before ``t`` (-1: none yet)."""
    return int(np.searchsorted(times, t + 1e-6)) - 1


def _climb_cmd(rec: dict[str, Any]) -> float | None:
    for s in rec.get("sent") or []:
        if s.get("kind") == "change_altitude" and isinstance(s.get("climb_m_s"), int | float):
            return float(s["climb_m_s"])
    c = rec.get("cmd")
    return float(c[2]) if c and len(c) >= 3 else None


def classify(
    result: SimResult,
    params: Params,
    visible: NDArray[np.bool_],
    vis_fn: Visible,
    *,
    flown_centre_xy_m: FloatArray | None = None,
    flown_height_m: FloatArray | None = None,
    ticks: Sequence[Sequence[dict[str, Any]]] | None = None,
    tick_offset_s: float = 0.0,
    convoy_at: Callable[[float], tuple[float, float]] | None = None,
    marginal_m: float = 1.0,
    stale_track_s: float = 1.5,
    pred_err_m: float = 2.0,
    ring_points: int = 36,
) -> list[OutSample]:
    """Every out-of-communication sample of ``visible`` (n_uav, T) with its cause.

    ``flown_*``: the orbits the UAVs were told to fly at the true convoy positions (default:
    the result's own orbits). ``ticks``: per UAV, the companion's tick-log records (``t`` on
    the time base ``sample time + tick_offset_s``), ``convoy_at(mission time)`` the true
    convoy position (both optional: SITL only)."""
    n_uav, n_t = visible.shape
    if result.states.shape[:2] != (n_uav, n_t):
        raise ValueError(f"visible {visible.shape} does not match states "
                         f"{result.states.shape[:2]}")
    centre = result.orbit_centre_xy_m if flown_centre_xy_m is None else flown_centre_xy_m
    height = result.orbit_height_m if flown_height_m is None else flown_height_m
    rd = params.orbit.r_d_m
    h_ant = params.feasible.convoy_antenna_height_m
    ring = np.linspace(0.0, 2 * math.pi, ring_points, endpoint=False)
    reach = reachable_height(result.t_s, height, params.envelope.climb_max_m_s,
                             params.envelope.sink_max_m_s)
    tick_t = [np.array([float(r["t"]) for r in tk]) for tk in ticks] if ticks else []
    out: list[OutSample] = []
    for j in range(n_uav):
        for k in np.flatnonzero(~visible[j]):
            st = result.states[j, k]
            x, y, z = float(st[IX]), float(st[IY]), float(st[IZ])
            climb = float(st[IV] * math.sin(st[IGAMMA]))
            cx, cy, h = float(centre[k, 0]), float(centre[k, 1]), float(height[k])
            t = float(result.t_s[k])
            conv = np.array([result.convoy_xy_m[k, 0], result.convoy_xy_m[k, 1], h_ant])
            if not all(math.isfinite(v) for v in (cx, cy, h)):
                out.append(OutSample(j, t, "no_orbit", math.nan, math.nan, climb, 0.0))
                continue
            r = math.hypot(x - cx, y - cy)
            phi = math.atan2(y - cy, x - cx)
            px, py = cx + rd * math.cos(phi), cy + rd * math.sin(phi)
            nudge = [(0, 0, marginal_m), (0, 0, -marginal_m), (marginal_m, 0, 0),
                  (-marginal_m, 0, 0), (0, marginal_m, 0), (0, -marginal_m, 0)]
            pts = np.array([[px, py, h], [x, y, h], [px, py, z],
                            *[[x + a, y + b, z + c] for a, b, c in nudge], [x, y, z],
                            [px, py, float(reach[k])],
                            *[[cx + rd * math.cos(a), cy + rd * math.sin(a), h] for a in ring]])
            v = vis_fn(conv, pts)
            flags: list[str] = []
            if v[3:9].any():
                flags.append("marginal")
            if z < h - marginal_m and not v[10]:
                flags.append("beyond_climb_limit")
            ring_vis = float(v[11:].mean())
            ex_h = result.orbit_height_m[k] if flown_height_m is not None else math.nan
            d_tab = float(h - ex_h) if math.isfinite(ex_h) else None
            rec: dict[str, Any] | None = None
            i = -1
            if ticks:
                i = _tick_at(tick_t[j], t + tick_offset_s)
                rec = ticks[j][i] if i >= 0 else None
            pred_e = age = phase = ccmd = None
            aimed_ok = True
            if rec is not None:
                phase = t + tick_offset_s - float(rec["t"])
                age = rec.get("track_age_s")
                if i >= 1 and float(rec["t"]) - tick_t[j][i - 1] > 1.5 * params.companion.tick_s:
                    flags.append("late_tick")
                if age is None or age > stale_track_s:
                    flags.append("stale_track")
                if rec.get("cmd") is None or rec.get("state") not in ("engaged", "degraded"):
                    flags.append("not_commanding")
                ccmd = _climb_cmd(rec)
                pc = rec.get("convoy")
                if pc is not None and convoy_at is not None:
                    tx, ty = convoy_at(float(rec["t"]) - tick_offset_s)
                    pred_e = math.hypot(float(pc[0]) - tx, float(pc[1]) - ty)
                    if pred_e > pred_err_m:
                        flags.append("prediction_error")
                o0 = rec.get("orbit0")
                if o0 is not None and all(math.isfinite(float(q)) for q in o0):
                    a = math.atan2(y - float(o0[1]), x - float(o0[0]))
                    q = np.array([[float(o0[0]) + rd * math.cos(a),
                                   float(o0[1]) + rd * math.sin(a), float(o0[2])]])
                    aimed_ok = bool(vis_fn(conv, q)[0])
            if v[9]:
                cause = "sample_mismatch"
            elif not v[0]:
                cause = "table"
            elif not aimed_ok and "prediction_error" in flags:
                cause = "prediction"
            elif v[1]:
                cause = "climb_lag" if z < h else "too_high"
            elif v[2]:
                cause = "horizontal"
            else:
                cause = "height_and_horizontal"
            out.append(OutSample(j, t, cause, z - h, r - rd, climb, ring_vis, d_tab, ccmd,
                                 pred_e, age, phase, tuple(flags)))
    return out


def reachable_height(t_s: FloatArray, height_m: FloatArray, climb_max_m_s: float,
                     sink_max_m_s: float) -> FloatArray:
    """The height of an ideal UAV that starts on the first valid orbit height and follows the
    orbit height at most at the climb / sink limits (no anticipation); NaN orbits hold it."""
    out = np.full(len(t_s), np.nan)
    z = math.nan
    for k in range(len(t_s)):
        h = float(height_m[k])
        if not math.isfinite(z):
            z = h
        elif math.isfinite(h):
            dt = float(t_s[k] - t_s[k - 1])
            z += min(max(h - z, -sink_max_m_s * dt), climb_max_m_s * dt)
        out[k] = z
    return out


def climb_response(result: SimResult, ticks: Sequence[Sequence[dict[str, Any]]],
                   tick_offset_s: float = 0.0, min_ask_m_s: float = 1.0) -> dict[str, Any]:
    """Per UAV: the least-squares gain of the true vertical speed (at the first sample after
    each tick) against the climb asked in that tick, over ticks asking at least
    ``min_ask_m_s`` either way, and how many ticks that was."""
    gains: list[float | None] = []
    counts: list[int] = []
    for j, tk in enumerate(ticks):
        st = result.states[j]
        vz = st[:, IV] * np.sin(st[:, IGAMMA])
        ask, got = [], []
        for rec in tk:
            c = _climb_cmd(rec) if rec.get("cmd") is not None else None
            if c is None or abs(c) < min_ask_m_s:
                continue
            k = int(np.searchsorted(result.t_s, float(rec["t"]) - tick_offset_s + 1e-6))
            if k >= len(result.t_s) or not math.isfinite(float(vz[k])):
                continue
            ask.append(c)
            got.append(float(vz[k]))
        a, g = np.array(ask), np.array(got)
        gains.append(float((a * g).sum() / (a * a).sum()) if a.size else None)
        counts.append(int(a.size))
    return {"gain": gains, "ticks": counts, "min_ask_m_s": min_ask_m_s}


def _stats(a: Sequence[float | None]) -> dict[str, float] | None:
    x = np.array([v for v in a if v is not None and math.isfinite(v)], dtype=float)
    if not x.size:
        return None
    return {"min": float(x.min()), "median": float(np.median(x)), "max": float(x.max())}


def summarise(samples: Sequence[OutSample], n_uav: int = 2) -> dict[str, Any]:
    """The ``out_of_comm_causes`` section of metrics.json: counts per cause and UAV, the
    error ranges per cause, flag counts, and every sample."""
    per_cause: dict[str, Any] = {}
    for c in CAUSES:
        sel = [s for s in samples if s.cause == c]
        if not sel:
            continue
        per_cause[c] = {
            "per_uav": [sum(1 for s in sel if s.uav == j) for j in range(n_uav)],
            "dz_m": _stats([s.dz_m for s in sel]),
            "dr_m": _stats([s.dr_m for s in sel]),
            "climb_m_s": _stats([s.climb_m_s for s in sel]),
            "climb_cmd_m_s": _stats([s.climb_cmd_m_s for s in sel
                                     if s.climb_cmd_m_s is not None]),
        }
    flags: dict[str, list[int]] = {}
    for s in samples:
        for f in s.flags:
            flags.setdefault(f, [0] * n_uav)[s.uav] += 1
    return {"total": [sum(1 for s in samples if s.uav == j) for j in range(n_uav)],
            "causes": per_cause, "flags": flags,
            "samples": [{k: (round(v, 3) if isinstance(v, float) else v)
                         for k, v in asdict(s).items()} for s in samples]}


def markdown_line(section: dict[str, Any]) -> str:
    """One line for report.md: the causes with per-UAV counts and the height/radial errors."""
    if not section.get("samples"):
        cr = section.get("climb_response") or {}
        tail = ""
        if cr.get("gain") and all(g is not None for g in cr["gain"]):
            tail = "; climb flown / asked (gain) " + "/".join(f"{g:.2f}" for g in cr["gain"])
        return "- out-of-communication causes: none out" + tail
    parts = []
    for c, d in section["causes"].items():
        n = "/".join(str(v) for v in d["per_uav"])
        ext = ""
        if c in ("climb_lag", "too_high") and d["dz_m"]:
            ext = f", dz {d['dz_m']['min']:+.0f}..{d['dz_m']['max']:+.0f} m"
            if d.get("climb_cmd_m_s") and d.get("climb_m_s"):
                ext += (f", median climb {d['climb_m_s']['median']:.1f} m/s (asked "
                        f"{d['climb_cmd_m_s']['median']:.1f})")
        elif c in ("horizontal", "height_and_horizontal") and d["dr_m"]:
            ext = f", dr {d['dr_m']['min']:+.0f}..{d['dr_m']['max']:+.0f} m"
        parts.append(f"{CAUSE_LABELS[c]} {n}{ext}")
    flags = "; ".join(f"{k} {'/'.join(map(str, v))}" for k, v in section["flags"].items())
    cr = section.get("climb_response") or {}
    resp = ""
    if cr.get("gain") and all(g is not None for g in cr["gain"]):
        resp = ("; climb flown / asked (gain) " + "/".join(f"{g:.2f}" for g in cr["gain"]))
    return ("- out-of-communication causes (UAV1/UAV2): " + "; ".join(parts)
            + (f" (flags: {flags})" if flags else "") + resp)


# --- entry points ----------------------------------------------------------------------------
def for_kinematic(case: str, table: Path | None, params: Params | None = None,
                  guidance: str = "nmpc") -> tuple[dict[str, Any], dict[str, Any]]:
    """Fly a kinematic case (exact orbits, or the table's) and diagnose it:
    (metrics, out_of_comm_causes)."""
    from companion.params import load_default_params
    from gcs_bridge.urban import load_default_map
    from sim.metrics import visible_mask
    from sim.scenarios import run_case, table_orbits

    p = params or load_default_params()
    umap = load_default_map()
    src = table_orbits(table, umap) if table is not None else None
    r = run_case(case, guidance, p, umap=umap, orbit_source=src,
                 orbits_label=f"table:{table}" if table else "exact")
    res = r.result  # orbits: the exact ones at the true convoy (run_case re-scored them)
    vis = visible_mask(res, umap, p)
    fc = fh = None
    if src is not None:
        lk = src.lookup(res.convoy_xy_m)
        fc, fh = lk.centre_xy_m, lk.height_m
    samples = classify(res, p, vis, _exact(umap, p.feasible.r_com_max_m),
                       flown_centre_xy_m=fc, flown_height_m=fh)
    return r.metrics, summarise(samples, vis.shape[0])


def for_mission(result: SimResult, run: Any, umap: Any, visible: NDArray[np.bool_],
                flown_centre_xy_m: FloatArray, flown_height_m: FloatArray) -> dict[str, Any]:
    """The SITL report's section: ``result`` scored against the exact orbits, the table's
    orbits flown, the companions' tick logs."""
    from sim.mission import FOLLOWERS
    from sim.report import _ticks

    ticks = [_ticks(run.logs.get(name, Path("/nonexistent"))) for name, _ in FOLLOWERS]
    p = run.params
    samples = classify(result, p, visible, _exact(umap, p.feasible.r_com_max_m),
                       flown_centre_xy_m=flown_centre_xy_m, flown_height_m=flown_height_m,
                       ticks=ticks, tick_offset_s=run.t0_sim_s, convoy_at=run.truth.convoy_at)
    out = summarise(samples, visible.shape[0])
    out["climb_response"] = climb_response(result, ticks, run.t0_sim_s)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sim.diagnose", description=__doc__.split(
        "\n\n")[0])
    sub = ap.add_subparsers(dest="what", required=True)
    k = sub.add_parser("kinematic", help="fly a case on the kinematic backend and diagnose it")
    k.add_argument("case")
    k.add_argument("--table", type=Path, default=None, help="orbit table (default: exact)")
    k.add_argument("--guidance", default="nmpc", choices=("nmpc", "lvfg"))
    m = sub.add_parser("mission", help="diagnose a SITL report folder (relay-sim mission)")
    m.add_argument("folder", type=Path)
    ap.add_argument("--json", action="store_true", help="print the whole section as JSON")
    args = ap.parse_args(argv)
    if args.what == "kinematic":
        if args.table is not None and not args.table.is_file():
            print(f"python -m sim.diagnose: no table {args.table}", file=sys.stderr)
            return 2
        metrics, sec = for_kinematic(args.case, args.table, guidance=args.guidance)
        head = f"{args.case} {args.guidance} kinematic: out of comm. {metrics['out_of_comm']}"
    else:
        f = args.folder / "metrics.json"
        if not f.is_file():
            print(f"python -m sim.diagnose: no {f} (run relay-sim mission --report-from "
                  f"{args.folder} first)", file=sys.stderr)
            return 2
        doc = json.loads(f.read_text())
        sec = doc["metrics"].get("out_of_comm_causes")
        if sec is None:
            print(f"python -m sim.diagnose: {f} has no out_of_comm_causes (remake it with "
                  f"relay-sim mission --report-from {args.folder})", file=sys.stderr)
            return 2
        head = f"{args.folder}: out of comm. {doc['metrics']['out_of_comm']}"
    print(head)
    print(markdown_line(sec))
    if args.json:
        print(json.dumps(sec, indent=1))
    else:
        for s in sec["samples"]:
            print(f"  uav{s['uav'] + 1} t={s['t_s']:5.1f} {s['cause']:22s} dz={s['dz_m']:+6.1f} "
                  f"dr={s['dr_m']:+6.1f} climb={s['climb_m_s']:+.1f} (asked "
                  f"{s['climb_cmd_m_s'] if s['climb_cmd_m_s'] is not None else '-'}) "
                  f"ring={s['ring_visible']:.2f} {','.join(s['flags'])}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
