"""Process faults in the whole SITL mission, measured: Case 1 (NMPC, ArduPlane personality,
every part its own OS process, 4x real time) flown without a fault and once with each of

- ``gcs@20+8``: the GCS bridge's track publisher (relay-gcs convoy) killed 20 s into the
  route and restarted 8 s later (longer than track_predict_s: the companions hold);
- ``uav2@30+3`` / ``uav1@30+3``: that UAV's companion killed and restarted 3 s later;

same route, same start layout. Per run: out-of-communication samples per UAV and both at
once (ground truth, exact LOS + range), orbit distance and height error (the report's Table
II figures), companion ticks in each state, the largest tick-to-tick bank-command step; per
fault: the track/status gap, the restarted process's boot time, the out-of-communication
samples inside the fault window (kill to 10 s after it is heard again), time to re-engage.

Each set is flown ``REPEATS`` times (the runs differ: the world paces on wall time and the
companions tick on its clock); figures are medians with [min-max]. "Out of comm. from AT s
to the end, without / with" compares the same stretch of the route in the fault-free runs.

Run: ``.venv/bin/python -m sim.bench mission_faults`` (``--quick``: one set, 35 s of route,
faults at 10-12 s). Needs the cached orbit table (built if missing, not timed).
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

import numpy as np

REPEATS = 3
FULL = (None, "gcs@20+8", "uav2@30+3", "uav1@30+3")
QUICK = (None, "gcs@10+8", "uav2@12+3")


def _fly(table: Path, params_path: Path, out: Path, fault: str | None,
         duration_s: float | None) -> dict[str, Any]:
    from sim.mission import FOLLOWERS, MissionConfig, run_mission
    from sim.mission_faults import add_to_report, parse_fault
    from sim.report import write_report

    cfg = MissionConfig(case="case1", table_path=table, out_dir=out, params_path=params_path,
                        duration_s=duration_s, relay=False, monitor=False, progress=False,
                        faults=() if fault is None else (parse_fault(fault),))
    run = run_mission(cfg)
    doc = add_to_report(run, write_report(run, plots=False))
    s = run.truth.samples
    return {"fault": fault or "none", "metrics": doc["metrics"], "faults": doc["faults"],
            "sim_rate": run.sim_rate, "t_s": list(s.t_s),
            "in_comm": [list(s.in_comm.get(sid, [])) for _, sid in FOLLOWERS]}


def _out_from(r: dict[str, Any], t_from_s: float) -> list[int]:
    """Out-of-communication samples per UAV and both from mission time ``t_from_s`` on."""
    ks = [k for k, t in enumerate(r["t_s"]) if t >= t_from_s]
    a, b = r["in_comm"]
    return [sum(1 for k in ks if not a[k]), sum(1 for k in ks if not b[k]),
            sum(1 for k in ks if not a[k] and not b[k])]


def _med(vals: list[Any], fmt: str = "{:g}") -> str:
    v = sorted(x for x in vals if x is not None)
    if not v:
        return "-"
    m = float(np.median(v))
    return fmt.format(m) if len(v) == 1 else f"{fmt.format(m)} [{fmt.format(v[0])}-{fmt.format(v[-1])}]"


def run(quick: bool) -> dict[str, Any]:
    from companion.params import default_params_path
    from sim.mission_faults import parse_fault
    from sim.mission_table import ensure_table

    params_path = default_params_path()
    table = ensure_table(params_path, progress=False)
    plan = QUICK if quick else FULL
    repeats = 1 if quick else REPEATS
    runs: dict[str, list[dict[str, Any]]] = {f or "none": [] for f in plan}
    with tempfile.TemporaryDirectory(prefix="bench-mission-faults-") as tmp:
        for rep in range(repeats):
            for k, fault in enumerate(plan):
                print(f"  [{rep + 1}/{repeats}] case1, fault {fault or 'none'} ...", flush=True)
                runs[fault or "none"].append(_fly(table, params_path, Path(tmp) / f"r{rep}-{k}",
                                                  fault, 35.0 if quick else None))
    rows: list[list[Any]] = [["repeats (median [min-max] below)", repeats, "runs per line"]]
    for tag, rs in runs.items():
        oc = [r["metrics"]["out_of_comm"] for r in rs]
        rows += [
            [f"{tag}: out of comm. uav1 / uav2 / both", " / ".join(
                _med([o[i] for o in oc]) for i in range(3)),
             f"samples of {rs[0]['metrics']['samples']}"],
            [f"{tag}: orbit distance / height", _med(
                [r["metrics"]["orbit_distance_m"] for r in rs], "{:.1f}") + " / " + _med(
                [r["metrics"]["height_m"] for r in rs], "{:.1f}"), "m"],
        ]
        states = sorted({(u, st) for r in rs for u, x in r["faults"]["ticks_by_state"].items()
                         for st in x})
        rows.append([f"{tag}: ticks by state", "; ".join(
            f"{u} {st} " + _med([r["faults"]["ticks_by_state"].get(u, {}).get(st, 0)
                                 for r in rs]) for u, st in states), "ticks"])
        rows.append([f"{tag}: largest bank-command step uav1 / uav2", " / ".join(
            _med([r["faults"]["max_roll_step_deg"].get(u) for r in rs], "{:.0f}")
            for u in ("uav1", "uav2")), "deg per tick"])
        if tag == "none":
            continue
        f = parse_fault(tag)
        base = [_out_from(r, f.at_s) for r in runs["none"]]
        with_f = [_out_from(r, f.at_s) for r in rs]
        rows.append([f"{tag}: out of comm. from {f.at_s:g} s to the end, without / with",
                     " / ".join(_med([o[i] for o in base]) for i in range(3)) + "  vs  " +
                     " / ".join(_med([o[i] for o in with_f]) for i in range(3)),
                     "uav1 / uav2 / both samples"])
        evs = [r["faults"]["events"][0] for r in rs]
        rows += [
            [f"{tag}: gap kill -> heard again / boot", _med(
                [e.get("track_or_status_gap_s") for e in evs], "{:.2f}") + " / " + _med(
                [e.get("boot_wall_s") for e in evs], "{:.2f}"), "s sim / s wall"],
            [f"{tag}: engaged again after heard uav1 / uav2", " / ".join(
                _med([e["uavs"][u]["engaged_after_up_s"] for e in evs], "{:.2f}")
                for u in ("uav1", "uav2")), "s"],
            [f"{tag}: hand-backs / commands outside the envelope", sum(
                int(x["handed_back"]) for e in evs for x in e["uavs"].values()), str(sum(
                    x["outside_envelope"] for e in evs for x in e["uavs"].values()))],
        ]
        steps = [e["restart_step"] for e in evs if e.get("restart_step")]
        if steps:
            rows.append([f"{tag}: bank step first command vs last before kill / largest in "
                         "first 3 s", _med([x.get("roll_step_deg") for x in steps], "{:.1f}") +
                         " / " + _med([x.get("roll_max_step_first_deg") for x in steps],
                                      "{:.1f}"), "deg"])
    return {"runs": {k: [{x: y for x, y in r.items() if x not in ("t_s", "in_comm")}
                         for r in v] for k, v in runs.items()}, "table": rows}
