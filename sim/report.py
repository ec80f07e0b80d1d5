"""The report of one SITL mission: Table II metrics (JSON + Markdown), Fig. 8-style plots,
and the logs and .tlog files, all in one folder.

The SITL run is turned into the kinematic backend's :class:`sim.kinematic.SimResult` (ground
truth from the simulator world sampled every Ts of mission time, the commands each companion
had in force at that time, the desired orbit at the true convoy position), so that the same
metrics (:mod:`sim.metrics`) and plots (:mod:`sim.plots`) serve both backends.

Layout of ``OUT/``::

    metrics.json     Table II figures of this run + run facts (wall time, sim rate, counters)
    report.md        the same for people, with the paper's figures beside them
    plots/           Fig. 8-style figures (top view, orbit distance, height, phase, comm.)
    logs/            truth.jsonl (world ground truth, 10 Hz), uavN-ticks.jsonl (companion
                     per-tick logs), one .log per process
    tlogs/           MAVLink .tlog files (companion links and operator links)
"""

from __future__ import annotations

import importlib
import json
import math
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from sim.kinematic import SimResult
from sim.mission import FOLLOWERS, MissionRun
from sim.mission_repeat import Aggregate

# The paper's Table II (Oh et al., JGCD 2018; restated in shared/reference/equations.md):
# metric -> {case: (LVFG, NMPC)}; out of communication as (uav1, uav2, both).
PAPER_TABLE2: dict[str, dict[str, tuple[Any, Any]]] = {
    "orbit_distance_m": {"case1": (10.51, 5.11), "case2": (10.72, 6.76), "case3": (13.10, 6.35)},
    "height_m": {"case1": (5.80, 1.64), "case2": (6.77, 3.44), "case3": (5.41, 1.56)},
    "angular_separation_deg": {"case1": (23.05, 27.95), "case2": (31.36, 28.82),
                               "case3": (24.22, 20.13)},
    "u_v_effort_m": {"case1": (111.53, 75.47), "case2": (95.75, 75.29), "case3": (67.87, 27.99)},
    "u_chi_effort_rad": {"case1": (28.69, 28.49), "case2": (17.57, 16.93),
                         "case3": (16.45, 15.99)},
    "u_gamma_effort_rad": {"case1": (10.19, 3.73), "case2": (6.60, 4.18), "case3": (5.80, 2.09)},
    "out_of_comm": {"case1": ((28, 27, 5), (1, 1, 0)), "case2": ((26, 14, 9), (2, 3, 0)),
                    "case3": ((14, 16, 1), (2, 2, 0))},
}
PAPER_DURATION_S = {"case1": 70.0, "case2": 45.0, "case3": 40.0}
METRIC_LABELS = {
    "orbit_distance_m": "orbit distance abs(abs(r) - r_d) (m)",
    "height_m": "height (m)",
    "angular_separation_deg": "angular separation error (deg)",
    "u_v_effort_m": "u_v effort, integral abs(u_v - v0) (m)",
    "u_chi_effort_rad": "u_chi effort, integral abs(u_chi) (rad)",
    "u_gamma_effort_rad": "u_gamma effort, integral abs(u_gamma) (rad)",
    "out_of_comm": "out of comm., UAV1/UAV2 (both)",
}


def _ticks(path: Path) -> list[dict[str, Any]]:
    out: list[dict[str, Any]] = []
    if not path.is_file():
        return out
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except ValueError:
            continue
        if isinstance(rec, dict) and isinstance(rec.get("t"), int | float):
            out.append(rec)
    out.sort(key=lambda r: r["t"])
    return out


def _rates(t: np.ndarray, a: np.ndarray, angle: bool = False) -> np.ndarray:
    if len(t) < 2:
        return np.zeros_like(a)
    d = np.diff(a)
    if angle:
        d = np.remainder(d + math.pi, 2 * math.pi) - math.pi
    r = d / np.diff(t)
    return np.concatenate([r[:1], 0.5 * (r[1:] + r[:-1]), r[-1:]]) if len(r) > 1 else \
        np.concatenate([r, r])


def sitl_result(run: MissionRun, orbits: Any | None = None) -> SimResult:
    """The mission as a :class:`SimResult` (the kinematic backend's format)."""
    s = run.truth.samples
    p = run.params
    t = np.asarray(s.t_s, dtype=float)
    n = len(t)
    ids = [sid for _, sid in FOLLOWERS]
    states = np.zeros((len(ids), n, 8))
    cmds = np.zeros((len(ids), n, 3))
    solve = np.zeros((len(ids), n))
    status: list[list[str]] = []
    for j, (name, sid) in enumerate(FOLLOWERS):
        rows = np.asarray(s.uav.get(sid, [[math.nan] * 7] * n), dtype=float)[:n]
        states[j, :, 0:6] = rows[:, 0:6]
        states[j, :, 6] = _rates(t, rows[:, 3], angle=True)
        states[j, :, 7] = _rates(t, rows[:, 4])
        ticks = _ticks(run.logs.get(name, Path("/nonexistent")))
        tt = np.array([r["t"] for r in ticks]) if ticks else np.zeros(0)
        st: list[str] = []
        for k, tm in enumerate(t):
            i = int(np.searchsorted(tt, run.t0_sim_s + tm + 1e-6)) - 1
            rec = ticks[i] if i >= 0 else {}
            c = rec.get("cmd")
            if c and rec.get("state") in ("engaged", "degraded"):
                cmds[j, k] = (c[0], c[1], rec.get("u_wgamma", 0.0) or 0.0)
                solve[j, k] = (rec.get("solve_ms") or 0.0) * 1e-3
            else:  # not commanding: the nominal orbit control (no effort counted)
                cmds[j, k] = (p.uav.v0_m_s, 0.0, 0.0)
            st.append(str(rec.get("guidance") or rec.get("state") or "none"))
        status.append(st)
    convoy = np.asarray(s.convoy_xy_m, dtype=float).reshape(n, 2)
    oc = np.full((n, 2), math.nan)
    oh = np.full(n, math.nan)
    ov = np.zeros(n, dtype=bool)
    if orbits is not None and n:
        lk = orbits.lookup(convoy)
        oc, oh, ov = lk.centre_xy_m, lk.height_m, np.asarray(lk.valid, dtype=bool)
    fine = states[:, :, 0:3].copy()
    return SimResult(t_s=t, convoy_xy_m=convoy, states=states, commands=cmds,
                     orbit_centre_xy_m=oc, orbit_height_m=oh, orbit_valid=ov, status=status,
                     solve_time_s=solve, fine_xyz_m=fine, guidance=run.config.guidance,
                     counters=[run.summaries.get(name, {}).get("counters", {})
                               for name, _ in FOLLOWERS])


def table2(result: SimResult, run: MissionRun, umap: Any) -> dict[str, Any]:
    """Table II figures of the run (:func:`sim.metrics.table2_row`), with the in/out of
    communication flags of the mission's own ground-truth sampling (the same exact test)."""
    sm = importlib.import_module("sim.metrics")  # the NMPC area's metrics (shared)
    s = run.truth.samples
    vis: Any = np.array([s.in_comm.get(sid, []) for _, sid in FOLLOWERS], dtype=bool)
    if vis.shape != result.states.shape[:2]:
        vis = None  # (a short or torn truth log): let the metrics recompute them
    out: dict[str, Any] = sm.table2_row(result, umap, run.params, visible=vis)
    return out


def _xyz(row: Sequence[float]) -> tuple[float, float, float]:
    return (float(row[0]), float(row[1]), float(row[2]))


def chain_figures(run: MissionRun, umap: Any) -> dict[str, Any] | None:
    """How often the whole chain GCS - (relay UAV) - following UAV - convoy was connected, on
    the world's ground truth (exact LOS + range for every link), with and without the relay
    UAV. None when the mission flew no relay UAV."""
    from gcs_bridge.monitor.state import exact_link
    from sim.mission import RELAY

    s = run.truth.samples
    relay = s.uav.get(RELAY[1])
    if not relay or not s.t_s:
        return None
    link = exact_link(umap, run.params.feasible.r_com_max_m)
    gx, gy, gz = (float(v) for v in run.config.gcs_xyz)
    gcs = (gx, gy, gz)
    h_ant = run.params.feasible.convoy_antenna_height_m
    with_relay = without = 0
    for k, (cx, cy) in enumerate(s.convoy_xy_m):
        nodes: dict[str, tuple[float, float, float]] = {
            "gcs": gcs, "convoy": (cx, cy, h_ant), "relay": _xyz(relay[k])}
        for name, sid in FOLLOWERS:
            nodes[name] = _xyz(s.uav[sid][k])
        for use_relay in (True, False):
            names = [n for n in nodes if use_relay or n != "relay"]
            seen, todo = {"gcs"}, ["gcs"]
            while todo:
                a = todo.pop()
                for b in names:
                    if b not in seen and link(nodes[a], nodes[b]):
                        seen.add(b)
                        todo.append(b)
            if "convoy" in seen:
                if use_relay:
                    with_relay += 1
                else:
                    without += 1
    n = len(s.t_s)
    return {"samples": n, "connected_with_relay": with_relay / n,
            "connected_without_relay": without / n, "gcs_xyz": list(gcs)}


def _fmt(v: Any) -> str:
    if isinstance(v, list | tuple):
        return f"{v[0]}/{v[1]} ({v[2]})"
    if isinstance(v, float):
        return f"{v:.2f}"
    return str(v)


def markdown(doc: dict[str, Any]) -> str:
    cfg = doc["run"]
    case = cfg["case"]
    col = 1 if cfg["guidance"] == "nmpc" else 0
    lines = [
        f"# SITL mission report: {case}, {cfg['guidance'].upper()}, {cfg['personality']}",
        "",
        f"- mission: {doc['run']['duration_s']:.0f} s of convoy route after route time 0 "
        f"(simulator t0 = {doc['run']['t0_sim_s']:.1f} s), wind {cfg.get('wind') or 'none'}",
        f"- wall time {doc['run']['wall_s']:.1f} s; the world ran at {doc['run']['sim_rate']:.1f}x "
        "real time",
        f"- samples every Ts = {doc['run']['ts_s']} s; ground truth from the JSBSim world, "
        "out of communication by the exact LOS + range test",
        f"- parameters: {', '.join(cfg.get('overrides') or []) or 'as in the parameter file'}",
        "",
        "| metric | this run | paper (same method) |",
        "|---|---|---|",
    ]
    paper_ok = case in PAPER_TABLE2["height_m"]
    if paper_ok and doc["run"]["duration_s"] < PAPER_DURATION_S[case] - 1.0:
        lines.insert(-2, f"- shortened run: the paper's column is for the whole {case} "
                         f"({PAPER_DURATION_S[case]:.0f} s); efforts and counts are not "
                         "comparable")
        lines.insert(-2, "")
    for key, label in METRIC_LABELS.items():
        if key not in doc["metrics"]:
            continue
        ref = _fmt(PAPER_TABLE2[key][case][col]) if paper_ok else "-"
        lines.append(f"| {label} | {_fmt(doc['metrics'][key])} | {ref} |")
    lines += ["", "## Companions", ""]
    for name, summ in doc.get("companions", {}).items():
        c = summ.get("counters", {})
        lines.append(f"- {name}: final state {summ.get('state', '?')}, ticks {c.get('ticks')}, "
                     f"overruns {c.get('overruns')}, missed {c.get('missed_ticks')}, "
                     f"commands {c.get('commands')}, refused {c.get('refused')}; transitions "
                     f"{summ.get('transitions', {})}")
    if doc.get("relay_point"):
        rp = doc["relay_point"]
        moved = int(doc.get("relay_moves", 1)) - 1
        lines.append(f"- relay UAV loiter point ({rp['x_m']:.0f}, {rp['y_m']:.0f}) m at "
                     f"{rp['height_m']:.0f} m, radius {rp['radius_m']:.0f} m"
                     + (f" (moved {moved} time(s) off the GCS's no-fly zones; the last point"
                        f" shown)" if moved > 0 else ""))
    tve = doc["metrics"].get("table_vs_exact") or {}
    if tve.get("height_m_mean") is not None:
        lines.append(f"- the orbit table the companions flew differs from the exact orbits by "
                     f"{tve['centre_m_mean']:.1f} m (centre) and {tve['height_m_mean']:.1f} m "
                     f"(height) on average; against the table's orbits the errors are "
                     f"{tve['orbit_distance_vs_table_m']:.2f} m (orbit distance) and "
                     f"{tve['height_vs_table_m']:.2f} m (height)")
    nf = doc["metrics"].get("no_fly_min_clearance_m")
    segs = doc["metrics"].get("no_fly_segments")
    if segs:
        parts = [f"{g['from_s']:.1f}-{g['to_s']:.1f} s {g['zones']} zone(s)"
                 + (f", clearance {g['min_clearance_m']:.2f} m" if g["min_clearance_m"] is not None
                    else "") for g in segs]
        lines.append(f"- no-fly zones changed in flight (`logs/no_fly*.toml`, each scored from "
                     f"the time it was in force): {'; '.join(parts)}")
    if nf is not None:
        src = "the zones in force" if segs else "`logs/no_fly.toml`"
        lines.append(f"- no-fly zones ({src}): smallest horizontal clearance of "
                     f"either UAV {nf:.2f} m ({'never entered' if nf >= 0 else 'ENTERED'})")
    if doc["metrics"].get("out_of_comm_causes"):
        lines.append(importlib.import_module("sim.diagnose").markdown_line(
            doc["metrics"]["out_of_comm_causes"]))
    ch = doc["metrics"].get("chain")
    if ch:
        lines.append(f"- whole chain GCS - UAV - convoy connected (ground truth, exact LOS + "
                     f"range on every link): {100 * ch['connected_with_relay']:.0f} % of "
                     f"samples with the relay UAV, {100 * ch['connected_without_relay']:.0f} % "
                     f"without it (GCS at {tuple(round(v) for v in ch['gcs_xyz'])})")
    for note in doc.get("notes", []):
        lines.append(f"- note: {note}")
    lines += ["", "## Files", ""]
    for what, rel in doc.get("files", {}).items():
        lines.append(f"- {what}: `{rel}`")
    return "\n".join(lines) + "\n"


def write_report(run: MissionRun, plots: bool = True) -> dict[str, Any]:
    """Write metrics.json, report.md and plots/ into the run's folder; return the document."""
    from companion.orbit_table import OrbitTable
    from gcs_bridge.urban import load_default_map

    out = run.config.out_dir
    umap = load_default_map()
    sc = importlib.import_module("sim.scenarios")
    # scored as the kinematic runs are: against the exact orbits at the true convoy positions
    result = sitl_result(run, sc.exact_orbits(umap, run.params))
    with OrbitTable.load(run.config.table_path) as table:  # what the companions flew to
        lk = table.lookup(result.convoy_xy_m)
        d = np.hypot(*(lk.centre_xy_m - result.orbit_centre_xy_m).T)
        dh = np.abs(lk.height_m - result.orbit_height_m)
    metrics = table2(result, run, umap)
    zones = mission_zones(run, umap)
    if len(run.zone_schedule) > 1:  # the GCS's zones changed in flight: each from its time
        segs = no_fly_segments(result, run, umap)
        metrics["no_fly_segments"] = segs
        scored = [g["min_clearance_m"] for g in segs if g["min_clearance_m"] is not None]
        metrics["no_fly_min_clearance_m"] = min(scored) if scored else None
        zones = tuple(dict.fromkeys(z for g in segs for z in g.pop("_zones")))
    elif zones:
        metrics["no_fly_min_clearance_m"] = sc.no_fly_clearance(result, zones)
    metrics["chain"] = chain_figures(run, umap)
    ok = np.isfinite(d) & np.isfinite(dh)
    # diagnosis: how far the flown orbits (the table's) are from the exact ones, and the
    # errors against the orbits the companions were actually told to fly
    flown = replace(result, orbit_centre_xy_m=lk.centre_xy_m, orbit_height_m=lk.height_m,
                    orbit_valid=np.asarray(lk.valid, dtype=bool))
    e = importlib.import_module("sim.metrics").errors(flown, run.params)
    okf = np.asarray(flown.orbit_valid, dtype=bool) & np.isfinite(flown.orbit_height_m)
    metrics["table_vs_exact"] = {
        "centre_m_mean": float(d[ok].mean()) if ok.any() else None,
        "height_m_mean": float(dh[ok].mean()) if ok.any() else None,
        "orbit_distance_vs_table_m": float(e["orbit_distance_m"][:, okf].mean())
        if okf.any() else None,
        "height_vs_table_m": float(e["height_m"][:, okf].mean()) if okf.any() else None}
    metrics["out_of_comm_causes"] = _causes(result, run, umap, lk)
    np.savez_compressed(out / "samples.npz", t_s=result.t_s, convoy_xy_m=result.convoy_xy_m,
                        states=result.states, commands=result.commands,
                        orbit_centre_xy_m=result.orbit_centre_xy_m,
                        orbit_height_m=result.orbit_height_m)
    files = {"metrics": "metrics.json", "samples": "samples.npz"}
    for k, pth in run.logs.items():
        files[f"log {k}"] = str(pth.relative_to(out))
    for k, pth in run.tlogs.items():
        files[f"tlog {k}"] = str(pth.relative_to(out))
    notes = []
    if plots:
        try:
            files.update(_plots(result, umap, run, out / "plots", zones))
        except Exception as exc:  # no picture must cost the figures
            notes.append(f"plots not made: {exc.__class__.__name__}: {exc}")
    doc = {
        "run": _run_doc(run),
        "metrics": metrics,
        "companions": run.summaries,
        "relay_point": run.relay_point,
        "relay_moves": run.relay_moves,
        "files": files,
        "notes": notes,
    }
    (out / "metrics.json").write_text(json.dumps(doc, indent=2, default=str) + "\n")
    (out / "report.md").write_text(markdown(doc))
    return doc


def _causes(result: SimResult, run: MissionRun, umap: Any, flown: Any) -> dict[str, Any] | None:
    """Why each out-of-communication sample is out (:mod:`sim.diagnose`); None without the
    mission's own in/out flags."""
    s = run.truth.samples
    vis = np.array([s.in_comm.get(sid, []) for _, sid in FOLLOWERS], dtype=bool)
    if vis.shape != result.states.shape[:2]:
        return None
    diag = importlib.import_module("sim.diagnose")
    out: dict[str, Any] = diag.for_mission(result, run, umap, vis, flown.centre_xy_m,
                                           flown.height_m)
    return out


def _run_doc(run: MissionRun) -> dict[str, Any]:
    cfg = run.config
    return {"case": cfg.case, "guidance": cfg.guidance, "personality": cfg.personality,
            "wind": cfg.wind, "speedup": cfg.speedup, "duration_s": run.duration_s,
            "t0_sim_s": run.t0_sim_s, "ts_s": run.params.nmpc.ts_s, "wall_s": run.wall_s,
            "sim_rate": run.sim_rate, "monitor_url": run.monitor_url,
            "table": str(cfg.table_path), "overrides": list(cfg.overrides)}


def write_minimal_report(run: MissionRun, why: str) -> dict[str, Any]:
    """When the metrics or plots cannot be made: the ground-truth out-of-communication
    counts, the run facts and the files, and the reason the rest is missing."""
    out = run.config.out_dir
    per, both = run.truth.out_counts()
    files = {f"log {k}": str(p.relative_to(out)) for k, p in run.logs.items()}
    files.update({f"tlog {k}": str(p.relative_to(out)) for k, p in run.tlogs.items()})
    doc = {"run": _run_doc(run), "metrics": {"out_of_comm": [*per, both]},
           "missing": why, "companions": run.summaries, "relay_point": run.relay_point,
           "relay_moves": run.relay_moves,
           "files": files}
    (out / "metrics.json").write_text(json.dumps(doc, indent=2, default=str) + "\n")
    (out / "report.md").write_text(markdown(doc) + f"\nNot in this report: {why}\n")
    return doc


def no_fly_segments(result: SimResult, run: MissionRun, umap: Any) -> list[dict[str, Any]]:
    """Per GCS zone file of the mission (``--no-fly-at``): from when to when it was in
    force, its zones, and the smallest clearance of either UAV from them over those samples
    (``_zones``: the zones themselves, for the plots)."""
    from sim.mission_zones import zone_segments

    end = float(result.t_s[-1]) + 1e-6 if result.t_s.size else 0.0
    out = []
    for t0, t1, zs in zone_segments(run.config.out_dir, run.zone_schedule, umap.origin, end):
        sel = (result.t_s >= t0) & (result.t_s < t1)
        clear = None
        if zs and sel.any():
            clear = float(min(np.min(np.hypot(result.fine_xyz_m[:, sel, 0] - z.centre_x_m,
                                              result.fine_xyz_m[:, sel, 1] - z.centre_y_m)
                                     - z.radius_m) for z in zs))
        out.append({"from_s": t0, "to_s": min(t1, end), "zones": len(zs),
                    "min_clearance_m": clear, "_zones": zs})
    return out


def mission_zones(run: MissionRun, umap: Any) -> tuple[Any, ...]:
    """The no-fly zones the companions flew with (the copy the mission kept), or ()."""
    kept = run.config.out_dir / "logs" / "no_fly.toml"
    if not kept.is_file() or umap.origin is None:
        return ()
    from companion.no_fly import load_no_fly

    return load_no_fly(kept, umap.origin).zones


def _plots(result: SimResult, umap: Any, run: MissionRun, folder: Path,
           zones: tuple[Any, ...] = ()) -> dict[str, str]:
    sp = importlib.import_module("sim.plots")  # the NMPC area's Fig. 8-style figures
    folder.mkdir(parents=True, exist_ok=True)
    sp.fig8(result, umap, run.params, folder,
            title=f"SITL {Path(run.config.case).stem} {run.config.guidance.upper()} "
                  f"({run.config.personality})", no_fly=zones)
    return {f"plot {p.stem}": str(p.relative_to(run.config.out_dir))
            for p in sorted(folder.glob("*.png"))}


GUIDANCES = ("lvfg", "nmpc")  # Table II's column order; PAPER_TABLE2 tuples follow it


def _head(cases: Sequence[str], guidances: Sequence[str]) -> list[str]:
    head = "| metric | " + " | ".join(
        f"{c[-1:] and 'C' + c[-1]} {g.upper()} (paper)" for c in cases for g in guidances) + " |"
    return [head, "|---|" + "---|" * (len(guidances) * len(cases))]


def table2_side_by_side(rows: dict[tuple[str, str], dict[str, Any]],
                        cases: Sequence[str] = ("case1", "case2", "case3"),
                        guidances: Sequence[str] = GUIDANCES) -> str:
    """Markdown: this project's SITL Table II beside the paper's, LVFG and NMPC per case
    (or only the laws in ``guidances``)."""
    lines = _head(cases, guidances)
    for key, label in METRIC_LABELS.items():
        cells = []
        for c in cases:
            for g in guidances:
                got = rows.get((c, g), {}).get(key)
                ref = PAPER_TABLE2[key].get(c, (None, None))[GUIDANCES.index(g)]
                mine = _fmt(got) if got is not None else "-"
                cells.append(f"{mine} ({_fmt(ref) if ref is not None else '-'})")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _count(v: float) -> str:
    """A median count: 5, 5.5."""
    return str(int(v)) if v == int(v) else f"{v:.1f}"


def _repeated_cell(agg: Aggregate, key: str) -> str:
    if key == "out_of_comm":
        o = agg.out_of_comm
        if o is None:
            return "-"
        m, lo, hi = o.median, o.low, o.high
        return (f"{_count(m[0])}/{_count(m[1])} ({_count(m[2])}) [{lo[0]}-{hi[0]}/{lo[1]}-{hi[1]} "
                f"({lo[2]}-{hi[2]})], both out in {o.both_out_runs} of {o.n} runs")
    s = agg.figures.get(key)
    if s is None:
        return "-"
    few = f" n={s.n}" if s.n < agg.finished else ""
    return f"{s.median:.2f} [{s.low:.2f}-{s.high:.2f}]{few}"


def table2_repeated(aggs: dict[tuple[str, str], Aggregate],
                    cases: Sequence[str] = ("case1", "case2", "case3"),
                    guidances: Sequence[str] = GUIDANCES) -> str:
    """Markdown: Table II of repeated runs (:class:`sim.mission_repeat.Aggregate` per case and
    law): per cell the median over the runs that finished, [min-max] beside it, then the
    paper's figure in parentheses; out of communication as the median UAV1/UAV2 (both),
    the ranges, and in how many runs both UAVs were out at once (``n=`` in a cell: fewer
    runs than finished had that figure)."""
    lines = _head(cases, guidances)
    runs = []
    for c in cases:
        for g in guidances:
            a = aggs.get((c, g))
            if a is None:
                runs.append("-")
            else:
                failed = a.requested - a.finished
                runs.append(f"{a.finished} of {a.requested}" + (f" ({failed} failed)" if failed else ""))
    lines.append("| runs finished | " + " | ".join(runs) + " |")
    for key, label in METRIC_LABELS.items():
        cells = []
        for c in cases:
            for g in guidances:
                a = aggs.get((c, g))
                ref = PAPER_TABLE2[key].get(c, (None, None))[GUIDANCES.index(g)]
                mine = _repeated_cell(a, key) if a is not None else "-"
                cells.append(f"{mine} ({_fmt(ref) if ref is not None else '-'})")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
