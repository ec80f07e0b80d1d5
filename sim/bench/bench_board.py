"""Board (single core): the companion's NMPC tick with the process pinned to one core.

A child process is started under ``taskset -c 0`` (one core, one BLAS thread, as the
systemd unit runs it) and does what ``relay-companion preflight`` does, but for many ticks:
build the NMPC, then run the closed-loop sample problem (UAV starting off its orbit, the pair
UAV mirroring its last plan, orbits looked up in a real table file) and time each tick (table lookup + solve). Once
with the solver compiled to C (the default when the board has gcc) and once interpreted by
CasADi (a board without a compiler). The margin is the 500 ms tick budget minus the worst
tick.

``python -m sim.bench board [--quick]``
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any


def _child(backend: str, ticks: int, table_path: str) -> dict[str, Any]:
    """Runs in the pinned child: only companion (board) imports."""
    import resource

    t0 = time.perf_counter()
    import numpy as np

    from companion.guidance import GuidanceInput
    from companion.model import vehicle_state
    from companion.nmpc import Nmpc
    from companion.orbit_table import OrbitTable
    from companion.params import load_default_params
    from companion.preflight import mirrored_pair, sample_problem

    import_s = time.perf_counter() - t0
    params = load_default_params()
    table = OrbitTable.load(table_path)
    t1 = time.perf_counter()
    nmpc = Nmpc(params, backend=backend)
    build_s = time.perf_counter() - t1
    prob, lookup = sample_problem(params, table)
    ts, n = nmpc.ts_s, nmpc.horizon
    state = prob.state
    pair = None
    tick_s: list[float] = []
    statuses: dict[str, int] = {}
    for k in range(ticks):
        t = k * ts
        a = time.perf_counter()
        xy = prob.convoy_at(t + ts * np.arange(n + 1))
        orbits = lookup(xy)
        out = nmpc.step(GuidanceInput(state=state, orbits=orbits, radius_m=params.orbit.r_d_m,
                                      pair=pair))
        tick_s.append(time.perf_counter() - a)
        pair = mirrored_pair(out.plan, orbits.centre_xy_m)
        statuses[out.status.value] = statuses.get(out.status.value, 0) + 1
        state = vehicle_state(out.plan.states[1], t + ts)
    table.close()
    return {"backend": nmpc.backend, "note": nmpc.backend_note, "import_s": import_s,
            "build_s": build_s, "tick_s": tick_s, "statuses": statuses,
            "affinity": sorted(os.sched_getaffinity(0)),
            "max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0}


def _make_table(path: Path) -> None:
    import numpy as np

    from companion.orbit_table import GridSpec, table_params_hash, write_table
    from companion.params import load_default_params

    p = load_default_params()
    n = 400  # 400 x 400 cells of 1 m
    grid = GridSpec(origin_x_m=-200.0, origin_y_m=-200.0, step_m=1.0, nx=n, ny=n)
    off = np.zeros((n, n, 2))
    off[..., 0] = 10.0
    write_table(path, grid=grid, centre_offset_m=off, height_m=np.full((n, n), 60.0),
                height_std_m=np.full((n, n), 0.5), valid=np.ones((n, n), dtype=bool),
                map_hash="bench", params_hash=table_params_hash(p),
                height_inflate_std=p.tables.height_inflate_std)


def _pinned(backend: str, ticks: int, table: Path) -> dict[str, Any]:
    taskset = shutil.which("taskset")
    if taskset is None:
        raise RuntimeError("taskset (util-linux) is needed to pin the benchmark to one core")
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    cmd = [taskset, "-c", "0", sys.executable, "-m", "sim.bench.bench_board", "--child",
           backend, str(ticks), str(table)]
    res = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=1800,
                         cwd=Path(__file__).resolve().parents[2], check=False)
    if res.returncode != 0:
        raise RuntimeError(f"pinned child failed: {res.stderr[-2000:]}")
    out: dict[str, Any] = json.loads(res.stdout.strip().splitlines()[-1])
    return out


def _q(xs: list[float], q: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, int(round(q * (len(s) - 1))))]


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def run(quick: bool) -> dict[str, Any]:
    budget_s = 0.5
    ticks = {"codegen": 100 if quick else 600, "interpreted": 40 if quick else 200}
    rows: list[list[Any]] = [["cpu", _cpu_model(), ""], ["pinned to", "core 0 (taskset -c 0)", ""]]
    out: dict[str, Any] = {"budget_s": budget_s, "ticks": ticks, "cpu": _cpu_model()}
    with tempfile.TemporaryDirectory() as tmp:
        table = Path(tmp) / "bench.table"
        _make_table(table)
        for backend in ("codegen", "interpreted"):
            r = _pinned(backend, ticks[backend], table)
            t = r.pop("tick_s")
            worst, p99 = max(t), _q(t, 0.99)
            stats = {"median_ms": statistics.median(t) * 1e3, "p95_ms": _q(t, 0.95) * 1e3,
                     "p99_ms": p99 * 1e3, "max_ms": worst * 1e3,
                     "margin_worst_ms": (budget_s - worst) * 1e3,
                     "margin_worst_pct": 100 * (budget_s - worst) / budget_s}
            out[backend] = {**r, **stats, "n": len(t)}
            tag = r["backend"] if r["backend"] == backend else f"{backend}->{r['backend']}"
            rows += [
                [f"{tag}: import + build", f"{r['import_s']:.2f} + {r['build_s']:.2f}", "s"],
                [f"{tag}: tick median / p95 / p99", f"{stats['median_ms']:.2f} / "
                 f"{stats['p95_ms']:.2f} / {stats['p99_ms']:.2f}", "ms"],
                [f"{tag}: worst tick ({len(t)} ticks)", f"{stats['max_ms']:.1f}", "ms"],
                [f"{tag}: single-core margin (500 ms - worst)",
                 f"{stats['margin_worst_ms']:.0f} ({stats['margin_worst_pct']:.1f}%)", "ms"],
                [f"{tag}: statuses", json.dumps(r["statuses"]), ""],
                [f"{tag}: max RSS", f"{r['max_rss_mb']:.0f}", "MB"],
            ]
    out["table"] = rows
    return out


if __name__ == "__main__":
    if len(sys.argv) == 5 and sys.argv[1] == "--child":
        print(json.dumps(_child(sys.argv[2], int(sys.argv[3]), sys.argv[4])))
    else:
        print("usage: python -m sim.bench board [--quick]", file=sys.stderr)
        raise SystemExit(2)
