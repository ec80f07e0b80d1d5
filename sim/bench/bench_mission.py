"""The demo's wall time: Case 1 in SITL as separate processes (``relay-sim demo`` without
the table build), split into start-up, flight and report, and the pace the world held.

Quick: 20 s of Case 1, no plots. Full: the whole 70 s case with plots, NMPC, ArduPlane,
4x real time, as ``make demo`` flies it. Needs the cached orbit table (built if missing,
which is not timed here).
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Any


def run(quick: bool) -> dict[str, Any]:
    from companion.params import default_params_path
    from sim.mission import MissionConfig, MissionRun, run_mission
    from sim.mission_table import ensure_table
    from sim.report import write_report

    params_path = default_params_path()
    table = ensure_table(params_path, progress=False)
    marks: dict[str, float] = {}
    with tempfile.TemporaryDirectory(prefix="bench-mission-") as tmp:
        cfg = MissionConfig(case="case1", table_path=table, out_dir=Path(tmp) / "run",
                            params_path=params_path, duration_s=20.0 if quick else None,
                            progress=False)
        t0 = time.monotonic()

        def ready(_run: MissionRun) -> None:
            marks["ready"] = time.monotonic()

        run_ = run_mission(cfg, on_ready=ready)
        t_flown = time.monotonic()
        doc = write_report(run_, plots=not quick)
        t_end = time.monotonic()
    start_s = marks.get("ready", t0) - t0
    fly_s = t_flown - marks.get("ready", t0)
    m = doc["metrics"]
    return {
        "duration_s": run_.duration_s, "startup_s": start_s, "flight_s": fly_s,
        "report_s": t_end - t_flown, "total_s": t_end - t0, "sim_rate": run_.sim_rate,
        "metrics": m,
        "table": [
            ["mission simulated", f"{run_.duration_s + cfg.lead_s:.0f}", "s (incl. 15 s settle)"],
            ["start-up (all processes up, hand-over)", f"{start_s:.1f}", "s wall"],
            ["flight", f"{fly_s:.1f}", "s wall"],
            ["report (exact orbits, metrics, plots)", f"{t_end - t_flown:.1f}", "s wall"],
            ["total", f"{t_end - t0:.1f}", "s wall"],
            ["world pace while flying", f"{run_.sim_rate:.2f}", "x real time"],
            ["NMPC orbit distance / height", f"{m['orbit_distance_m']:.2f} / {m['height_m']:.2f}",
             "m"],
        ],
    }
