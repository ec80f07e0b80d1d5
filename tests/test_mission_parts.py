"""The mission orchestrator's parts: child-process handling (real processes), the truth log
sampler (real exact-LOS test on the default map), the table cache checks and the CLI's
rejections."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from sim.mission_procs import Children, MissionError, free_port, log_match, wait_for

PY = sys.executable


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie is dead for our purposes
    try:
        stat = Path(f"/proc/{pid}/stat").read_text().split()[2]
    except OSError:
        return False
    return stat != "Z"


def test_children_stop_a_stubborn_child_and_its_grandchild(tmp_path: Path) -> None:
    # the child ignores SIGINT and SIGTERM and has a grandchild in its process group
    code = (
        "import signal, subprocess, sys, time\n"
        "signal.signal(signal.SIGINT, signal.SIG_IGN)\n"
        "signal.signal(signal.SIGTERM, signal.SIG_IGN)\n"
        "g = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)'])\n"
        "print('GRANDCHILD', g.pid, flush=True)\n"
        "time.sleep(60)\n"
    )
    with Children(tmp_path) as kids:
        c = kids.start("stubborn", [PY, "-c", code])
        m = wait_for(lambda: log_match(c, r"GRANDCHILD (\d+)"), 20.0, "grandchild", kids)
        gpid = int(m.group(1))  # type: ignore[attr-defined]
        assert c.alive() and _alive(gpid)
        t0 = time.monotonic()
        kids.stop(c, grace_s=0.5)
        assert not c.alive()
        assert time.monotonic() - t0 < 10.0
    deadline = time.monotonic() + 5.0
    while _alive(gpid) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _alive(gpid), "the grandchild survived its process group's SIGKILL"
    assert "stubborn.log" in {p.name for p in tmp_path.iterdir()}


def test_children_stop_everything_on_an_exception(tmp_path: Path) -> None:
    pids = []
    with pytest.raises(RuntimeError, match="boom"), Children(tmp_path) as kids:
        for k in range(2):
            pids.append(kids.start(f"sleeper{k}", [PY, "-c", "import time; time.sleep(60)"])
                        .proc.pid)
        raise RuntimeError("boom")
    for pid in pids:
        assert not _alive(pid)


def test_a_dead_critical_child_fails_the_mission_with_its_log(tmp_path: Path) -> None:
    with Children(tmp_path) as kids:
        kids.start("quitter", [PY, "-c", "print('bad config, giving up'); raise SystemExit(3)"])
        kids.start("optional", [PY, "-c", "raise SystemExit(1)"], critical=False)
        with pytest.raises(MissionError, match=r"quitter exited with code 3(.|\n)*bad config"):
            wait_for(lambda: False, 20.0, "nothing", kids)


def test_a_second_run_in_the_same_folder_reads_its_own_log(tmp_path: Path) -> None:
    """A mission run again into the same --out folder must not find the first run's READY
    line (with the first run's ports) in the world's log."""
    for port in (1111, 2222):
        with Children(tmp_path) as kids:
            child = kids.start("world", [PY, "-c", f"print('READY {port}', flush=True)"])
            m = wait_for(lambda c=child: log_match(c, r"^READY (\d+)$"), 20.0, "READY", kids)
            assert m.group(1) == str(port)


def test_wait_for_times_out_naming_what(tmp_path: Path) -> None:
    with pytest.raises(MissionError, match=r"timed out after 0\.2 s waiting for the answer"):
        wait_for(lambda: None, 0.2, "the answer")


def test_a_missing_program_is_a_mission_error(tmp_path: Path) -> None:
    with Children(tmp_path) as kids, pytest.raises(MissionError, match="cannot start ghost"):
        kids.start("ghost", [str(tmp_path / "no-such-program")])


def test_free_port_is_bindable_on_loopback() -> None:
    import socket

    port = free_port()
    with socket.socket() as s:
        s.bind(("127.0.0.1", port))


# --- ground truth sampling ------------------------------------------------------------------
class _Line:
    """A straight convoy at 5 m/s from (450, 365) east (gcs_bridge Route interface)."""

    name = "line"

    def position_at(self, t: float) -> np.ndarray:
        return np.array([450.0 + 5.0 * t, 365.0])


def _truth_line(f, t: float, rows: list[tuple[int, float, float, float]]) -> None:
    f.write(json.dumps({"t": round(t, 3), "v": [
        {"id": i, "x": x, "y": y, "z": z, "chi": 1.0, "gamma": 0.0, "v": 20.0, "gs": 20.0,
         "roll": 0.0, "mode": "GUIDED", "armed": True, "flying": True} for i, x, y, z in rows]})
        + "\n")


def test_truth_tail_samples_every_ts_and_counts_out_of_comm(tmp_path: Path) -> None:
    from gcs_bridge.urban import load_default_map
    from sim.mission_truth import TruthTail

    umap = load_default_map()
    path = tmp_path / "truth.jsonl"
    tail = TruthTail(path, _Line(), umap, 300.0, 2.0, 0.5, (1, 2))
    tail.t0_s = 10.0
    tail.end_s = 4.0
    with path.open("w") as f:
        for k in range(0, 160):  # 0.0 .. 15.9 s of simulator time, 10 Hz
            t = 0.1 * k
            # UAV1 60 m above the convoy (in contact); UAV2 underground from t = 12 s
            z2 = -5.0 if t >= 12.0 else 60.0
            _truth_line(f, t, [(1, 450.0, 365.0, 60.0), (2, 460.0, 370.0, z2),
                               (3, 20.0, 30.0, 80.0)])
            if k == 80:  # a half-written file: the tail must pick up where it stopped
                f.flush()
                tail.poll()
                assert tail.samples.t_s == []  # before t0: nothing sampled
        f.write('{"t": 16.0, "v": [')  # a torn last line is left for later
    tail.poll()
    s = tail.samples
    assert s.t_s == [0.5 * k for k in range(9)]  # mission 0..4 s every Ts, nothing after end
    assert len(s.uav[3]) == 9 and len(s.in_comm[1]) == 9 and 3 not in s.in_comm
    assert s.in_comm[1] == [True] * 9
    assert s.in_comm[2] == [True] * 4 + [False] * 5  # sim t >= 12 s = mission t >= 2 s
    assert tail.out_counts() == ([0, 5], 0)
    np.testing.assert_allclose(s.convoy_xy_m[4], (460.0, 365.0))


def test_out_counts_both_at_once() -> None:
    from sim.mission_truth import TruthSamples

    s = TruthSamples(in_comm={1: [True, False, False, True], 2: [False, False, True, True]})
    assert s.out_counts((1, 2)) == ([2, 2], 1)


# --- inputs --------------------------------------------------------------------------------
def test_table_ok_names_what_is_wrong(tmp_path: Path, root: Path) -> None:
    from sim.mission_table import table_ok

    params = root / "params" / "default.toml"
    assert "does not exist" in (table_ok(tmp_path / "none.tbl", params) or "")
    bad = tmp_path / "bad.tbl"
    bad.write_bytes(b"not a table at all")
    assert table_ok(bad, params) is not None


def test_table_ok_refuses_a_table_fitted_with_an_older_kernel(tmp_path: Path, root: Path) -> None:
    """Same map and params hashes, but fitted by the builder's previous default: rebuild."""
    from companion.orbit_table import GridSpec, table_params_hash, write_table
    from companion.params import load_params
    from gcs_bridge.tables_gp import KERNEL_CENTRE, KERNEL_HEIGHT
    from gcs_bridge.urban import load_default_map
    from sim.mission_table import table_ok

    params = root / "params" / "default.toml"
    grid = GridSpec(0.0, 0.0, 10.0, 3, 3)

    def write(path: Path, gp: dict[str, str]) -> Path:
        return write_table(path, grid=grid, centre_offset_m=np.zeros((3, 3, 2)),
                           height_m=np.full((3, 3), 60.0), height_std_m=np.zeros((3, 3)),
                           valid=np.ones((3, 3), dtype=bool),
                           map_hash=load_default_map().map_hash,
                           params_hash=table_params_hash(load_params(params)),
                           height_inflate_std=0.0, gp=gp)

    old = write(tmp_path / "old.tbl", {"kernel_height": "rbf", "kernel_centre": "rbf"})
    assert "rbf/rbf" in (table_ok(old, params) or "")
    assert table_ok(write(tmp_path / "untagged.tbl", {}), params) is not None
    new = write(tmp_path / "new.tbl", {"kernel_height": KERNEL_HEIGHT,
                                       "kernel_centre": KERNEL_CENTRE})
    assert table_ok(new, params) is None


def test_initial_layout_rejects_a_route_outside_the_table(root: Path) -> None:
    from companion.datatypes import OrbitLookup
    from companion.params import load_default_params
    from sim.mission import initial_layout

    class Nowhere:
        def lookup(self, xy: np.ndarray) -> OrbitLookup:
            n = len(xy)
            return OrbitLookup(np.full((n, 2), np.nan), np.full(n, np.nan), np.zeros(n),
                               np.zeros(n, dtype=bool))

    with pytest.raises(MissionError, match="no valid orbit at route line's start"):
        initial_layout(Nowhere(), _Line(), load_default_params())


def test_initial_layout_puts_the_pair_180_degrees_apart_flying_ccw(root: Path) -> None:
    from companion.datatypes import OrbitLookup
    from companion.params import load_default_params
    from sim.mission import initial_layout

    class Here:
        def lookup(self, xy: np.ndarray) -> OrbitLookup:
            return OrbitLookup(np.array([[100.0, 200.0]]), np.array([60.0]), np.zeros(1),
                               np.ones(1, dtype=bool))

    a, b = initial_layout(Here(), _Line(), load_default_params())
    assert (a["x_m"], a["y_m"]) == pytest.approx((145.0, 200.0))
    assert (b["x_m"], b["y_m"]) == pytest.approx((55.0, 200.0))
    assert a["heading_deg"] == pytest.approx(0.0)  # east of the centre, CCW: heading north
    assert b["heading_deg"] == pytest.approx(180.0)
    assert a["height_m"] == b["height_m"] == 60.0


@pytest.mark.parametrize("argv, msg", [
    (["mission", "case1", "--speedup", "0"], "must be in 0.1..100"),
    (["mission", "case1", "--wind", "fast"], "--wind"),
    (["mission", "case1", "--gcs", "1"], "X,Y"),
    (["mission", "case1", "--duration", "-3"], "positive"),
    (["mission", "case1", "--realtime", "--speedup", "2"], "not allowed with"),
    (["mission", "case1", "--guidance", "pid"], "invalid choice"),
])
def test_cli_rejects_bad_arguments(argv: list[str], msg: str) -> None:
    res = subprocess.run([PY, "-m", "sim.cli", *argv], capture_output=True, text=True,
                         timeout=60)
    assert res.returncode == 2
    assert msg in res.stderr


def test_cli_rejects_a_bad_table_and_an_unknown_case(tmp_path: Path) -> None:
    bad = tmp_path / "bad.tbl"
    bad.write_bytes(b"garbage")
    res = subprocess.run([PY, "-m", "sim.cli", "mission", "case1", "--table", str(bad)],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 1 and f"--table {bad}" in res.stderr
    from sim.mission import MissionError, load_case_route

    with pytest.raises(MissionError, match="no built-in route 'case9'"):
        load_case_route("case9")
    with pytest.raises(MissionError, match="does not exist"):
        load_case_route(str(tmp_path / "nope.csv"))


def test_report_from_a_folder_without_a_run_is_refused(tmp_path: Path) -> None:
    res = subprocess.run([PY, "-m", "sim.cli", "mission", "--report-from", str(tmp_path)],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 1 and "no readable run.json" in res.stderr
    res = subprocess.run([PY, "-m", "sim.cli", "mission"], capture_output=True, text=True,
                         timeout=60)
    assert res.returncode == 2 and "give a CASE" in res.stderr


def test_markdown_puts_the_paper_beside_the_run() -> None:
    from sim.report import markdown, table2_side_by_side

    doc = {"run": {"case": "case1", "guidance": "nmpc", "personality": "ardupilot",
                   "wind": None, "duration_s": 70.0, "t0_sim_s": 9.0, "wall_s": 40.0,
                   "sim_rate": 4.0, "ts_s": 0.5},
           "metrics": {"orbit_distance_m": 3.25, "height_m": 1.0, "out_of_comm": [1, 2, 0]},
           "companions": {}, "files": {"metrics": "metrics.json"}}
    md = markdown(doc)
    assert "| orbit distance abs(abs(r) - r_d) (m) | 3.25 | 5.11 |" in md
    assert "| out of comm., UAV1/UAV2 (both) | 1/2 (0) | 1/1 (0) |" in md
    assert "shortened run" not in md
    doc["run"]["duration_s"] = 20.0
    assert "shortened run: the paper's column is for the whole case1 (70 s)" in markdown(doc)
    side = table2_side_by_side({("case1", "nmpc"): doc["metrics"]})
    assert "3.25 (5.11)" in side and "- (10.51)" in side


def test_param_overrides_write_a_valid_file_and_refuse_bad_ones(tmp_path: Path, root: Path) -> None:
    from companion.params import load_params
    from sim.mission_params import apply_overrides, parse_override

    base = root / "params" / "default.toml"
    out = apply_overrides(base, ["uav.tau_v_s=1.33", "nmpc.max_iter=12"], tmp_path / "p.toml")
    p = load_params(out)
    assert p.uav.tau_v_s == pytest.approx(1.33) and p.nmpc.max_iter == 12
    assert p.uav.tau_wchi_s == load_params(base).uav.tau_wchi_s  # the rest untouched
    with pytest.raises(ValueError, match=r"SECTION\.KEY=VALUE"):
        parse_override("tau_v_s=1")
    with pytest.raises(ValueError, match="shapes the orbit table"):
        parse_override("orbit.r_d_m=60")
    with pytest.raises(ValueError, match="no key 'tau_x' in \\[uav\\]"):
        apply_overrides(base, ["uav.tau_x=1"], tmp_path / "q.toml")
    with pytest.raises(ValueError, match=r"--set uav\.tau_v_s=fast"):
        apply_overrides(base, ["uav.tau_v_s=fast"], tmp_path / "r.toml")


def test_before_stop_callbacks_run_before_the_children_stop(tmp_path: Path) -> None:
    seen = []
    with Children(tmp_path) as kids:
        c = kids.start("sleeper", [PY, "-c", "import time; time.sleep(60)"])
        kids.before_stop(lambda: seen.append(c.alive()))
        kids.before_stop(lambda: 1 / 0)  # a failing callback does not stop the others
        kids.before_stop(lambda: seen.append("second"))
    assert seen == [True, "second"] and not c.alive()
