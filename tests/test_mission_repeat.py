"""`relay-sim mission all --repeat K`: the aggregation (sim.mission_repeat), the repeated
Table II (sim.report.table2_repeated), the CLI's refusals and the flights it asks for.

No SITL here: `fly_one` is replaced by a stand-in returning hand-written metric dicts (the
real end-to-end missions are tests/test_mission_sitl.py and tests/test_fault_mission*.py).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

import pytest

from sim import cli as sim_cli
from sim.commands import mission_cmd
from sim.mission_repeat import Aggregate, OutSpread, Spread, aggregate, flight_order, spread
from sim.report import table2_repeated, table2_side_by_side

FULL = {"orbit_distance_m": 9.0, "height_m": 15.0, "angular_separation_deg": 30.0,
        "u_v_effort_m": 70.0, "u_chi_effort_rad": 20.0, "u_gamma_effort_rad": 4.0,
        "out_of_comm": [5, 11, 4]}


def m(**kw: Any) -> dict[str, Any]:
    return {**FULL, **kw}


# --- aggregation ---------------------------------------------------------------------------
def test_median_min_max_of_odd_and_even_counts() -> None:
    assert spread([3.0, 1.0, 2.0]) == Spread(2.0, 1.0, 3.0, 3)
    assert spread([4.0, 1.0, 2.0, 10.0]) == Spread(3.0, 1.0, 10.0, 4)  # mean of the middle two
    assert spread([7.5]) == Spread(7.5, 7.5, 7.5, 1)
    # not numbers / not finite are not figures
    assert spread([None, math.nan, math.inf, "x", True, 2.0]) == Spread(2.0, 2.0, 2.0, 1)
    assert spread([]) is None and spread([None, math.nan]) is None


def test_aggregate_skips_failed_runs_and_missing_figures() -> None:
    runs = [m(orbit_distance_m=8.0), None, m(orbit_distance_m=12.0, height_m=math.nan),
            {"out_of_comm": [1, 0, 0]}]  # a minimal report: only the counts
    a = aggregate(runs)
    assert (a.requested, a.finished) == (4, 3)
    assert a.figures["orbit_distance_m"] == Spread(10.0, 8.0, 12.0, 2)
    assert a.figures["height_m"] == Spread(15.0, 15.0, 15.0, 1)
    assert a.out_of_comm == OutSpread((5.0, 11.0, 4.0), (1, 0, 0), (5, 11, 4), 2, 3)
    none = aggregate([None, None])
    assert none.finished == 0 and none.out_of_comm is None
    assert all(v is None for v in none.figures.values())


def test_out_of_comm_medians_and_the_both_out_count() -> None:
    # the brief's PX4 Case 3 NMPC example, six of its runs
    counts = [[5, 5, 0], [5, 11, 4], [6, 11, 5], [9, 11, 5], [6, 7, 0], [8, 2, 0]]
    o = aggregate([m(out_of_comm=c) for c in counts]).out_of_comm
    assert o is not None
    assert o.median == (6.0, 9.0, 2.0)  # each column its own median (even count: mean)
    assert (o.low, o.high) == ((5, 2, 0), (9, 11, 5))
    assert (o.both_out_runs, o.n) == (3, 6)
    # malformed counts are left out, not crashed on
    o2 = aggregate([m(out_of_comm=[1, 2]), m(out_of_comm=[-1, 0, 0]), m(out_of_comm=[1.5, 0, 0]),
                    m(out_of_comm=[0, 0, 0])]).out_of_comm
    assert o2 is not None and (o2.n, o2.both_out_runs) == (1, 0)


def test_flight_order_interleaves_the_repeats() -> None:
    assert flight_order(("case1", "case2"), ("lvfg", "nmpc"), 2) == [
        (1, "case1", "lvfg"), (1, "case1", "nmpc"), (1, "case2", "lvfg"), (1, "case2", "nmpc"),
        (2, "case1", "lvfg"), (2, "case1", "nmpc"), (2, "case2", "lvfg"), (2, "case2", "nmpc")]
    for bad in (0, 21):
        with pytest.raises(ValueError, match=r"not in 1\.\.20"):
            flight_order(("case1",), ("nmpc",), bad)


def test_repeated_table_cells() -> None:
    aggs: dict[tuple[str, str], Aggregate] = {
        ("case3", "nmpc"): aggregate([m(orbit_distance_m=8.0, out_of_comm=[5, 5, 0]),
                                      m(orbit_distance_m=9.5, out_of_comm=[5, 11, 4]), None,
                                      {"out_of_comm": [6, 11, 5]}])}
    md = table2_repeated(aggs, ("case3",), ("nmpc",))
    lines = md.splitlines()
    assert lines[0] == "| metric | C3 NMPC (paper) |"
    assert lines[2] == "| runs finished | 3 of 4 (1 failed) |"
    assert "| orbit distance abs(abs(r) - r_d) (m) | 8.75 [8.00-9.50] n=2 (6.35) |" in lines
    assert "| height (m) | 15.00 [15.00-15.00] n=2 (1.56) |" in lines
    assert ("| out of comm., UAV1/UAV2 (both) | 5/11 (4) [5-6/5-11 (0-5)], both out in 2 of 3 "
            "runs (2/2 (0)) |") in lines
    both = table2_repeated(aggs, ("case3",))  # LVFG column not flown
    assert both.splitlines()[2] == "| runs finished | - | 3 of 4 (1 failed) |"
    assert "| height (m) | - (5.41) | 15.00 [15.00-15.00] n=2 (1.56) |" in both


# the table of one run per case, as it was before --repeat existed (pinned from that code)
BEFORE = (
    "| metric | C1 LVFG (paper) | C1 NMPC (paper) | C2 LVFG (paper) | C2 NMPC (paper) | "
    "C3 LVFG (paper) | C3 NMPC (paper) |\n|---|---|---|---|---|---|---|\n"
    "| orbit distance abs(abs(r) - r_d) (m) | 20.50 (10.51) | 9.00 (5.11) | - (10.72) | "
    "- (6.76) | - (13.10) | 10.12 (6.35) |\n"
    "| height (m) | 12.25 (5.80) | 15.00 (1.64) | - (6.77) | - (3.44) | - (5.41) | - (1.56) |\n"
    "| angular separation error (deg) | - (23.05) | 30.00 (27.95) | - (31.36) | - (28.82) | "
    "- (24.22) | - (20.13) |\n"
    "| u_v effort, integral abs(u_v - v0) (m) | - (111.53) | 70.00 (75.47) | - (95.75) | "
    "- (75.29) | - (67.87) | - (27.99) |\n"
    "| u_chi effort, integral abs(u_chi) (rad) | - (28.69) | 20.00 (28.49) | - (17.57) | "
    "- (16.93) | - (16.45) | - (15.99) |\n"
    "| u_gamma effort, integral abs(u_gamma) (rad) | - (10.19) | 4.00 (3.73) | - (6.60) | "
    "- (4.18) | - (5.80) | - (2.09) |\n"
    "| out of comm., UAV1/UAV2 (both) | 3/4 (1) (28/27 (5)) | 5/11 (4) (1/1 (0)) | "
    "- (26/14 (9)) | - (2/3 (0)) | - (14/16 (1)) | 0/0 (0) (2/2 (0)) |\n")
BEFORE_ROWS = {("case1", "lvfg"): {"orbit_distance_m": 20.5, "height_m": 12.25,
                                   "out_of_comm": [3, 4, 1]},
               ("case1", "nmpc"): FULL,
               ("case3", "nmpc"): {"orbit_distance_m": 10.125, "out_of_comm": [0, 0, 0]}}


def test_one_run_table_is_unchanged() -> None:
    assert table2_side_by_side(BEFORE_ROWS) == BEFORE


# --- the CLI -------------------------------------------------------------------------------
def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="relay-sim mission")
    mission_cmd.add_arguments(p)
    return p


@pytest.mark.parametrize(("value", "says"), [
    ("0", "--repeat 0 not in 1..20"), ("-3", "--repeat -3 not in 1..20"),
    ("21", "--repeat 21 not in 1..20"), ("2.5", "'2.5': a whole number of runs, 1..20"),
    ("many", "'many': a whole number of runs, 1..20")])
def test_cli_refuses_a_bad_repeat(value: str, says: str,
                                  capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as e:
        parser().parse_args(["all", f"--repeat={value}"])
    assert e.value.code == 2
    assert says in capsys.readouterr().err


def test_cli_accepts_repeat_and_guidance() -> None:
    a = parser().parse_args(["all", "--repeat", "20", "--guidance", "nmpc"])
    assert (a.repeat, a.guidance) == (20, "nmpc")
    a = parser().parse_args(["case1"])
    assert (a.repeat, a.guidance) == (1, None)
    assert mission_cmd.plan(a) is None  # one plain run, NMPC
    assert mission_cmd.plan(parser().parse_args(["all"])) == (mission_cmd.CASES, ("lvfg", "nmpc"))
    assert mission_cmd.plan(parser().parse_args(["all", "--guidance", "lvfg"])) == (
        mission_cmd.CASES, ("lvfg",))
    assert mission_cmd.plan(parser().parse_args(["case3", "--repeat", "3"])) == (
        ("case3",), ("nmpc",))
    assert mission_cmd.plan(parser().parse_args(["case2", "--guidance", "both"])) == (
        ("case2",), ("lvfg", "nmpc"))


def test_cli_refuses_no_fly_with_lvfg_and_a_bad_zone_file(tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    for argv in (["case1", "--guidance", "lvfg"], ["case1", "--guidance", "both"], ["all"]):
        with pytest.raises(ValueError, match="--no-fly needs --guidance nmpc"):
            mission_cmd.plan(parser().parse_args([*argv, "--no-fly", "z.toml"]))
    assert mission_cmd.plan(parser().parse_args(["all", "--guidance", "nmpc", "--no-fly",
                                                 "z.toml"])) == (mission_cmd.CASES, ("nmpc",))
    bad = tmp_path / "z.toml"
    bad.write_text("[[zone]]\nx_m = 1\ny_m = 2\nradius_m = 0\n")
    assert mission_cmd.run(parser().parse_args(["case1", "--no-fly", str(bad)])) == 2
    assert "radius_m must be in (0, 5000]" in capsys.readouterr().err
    assert mission_cmd.run(parser().parse_args(["case1", "--guidance", "lvfg", "--no-fly",
                                                str(bad)])) == 2
    assert "LVFG only turns away from no-fly zones" in capsys.readouterr().err
    assert mission_cmd.run(parser().parse_args(["case1", "--no-fly-via", "gcs"])) == 2
    assert "--no-fly-via gcs needs --no-fly FILE" in capsys.readouterr().err


class Fleet:
    """Stand-in for fly_one: records each flight, returns made-up metrics (or fails)."""

    def __init__(self, fail: set[tuple[int, str, str]] | None = None) -> None:
        self.flown: list[tuple[str, str, Path]] = []
        self.shots: list[Path | None] = []
        self.fail = fail or set()

    def __call__(self, cfg: Any, plots: bool) -> dict[str, Any]:
        self.flown.append((cfg.case, cfg.guidance, cfg.out_dir))
        self.shots.append(cfg.monitor_shot)
        n = sum(1 for c, g, _ in self.flown if (c, g) == (cfg.case, cfg.guidance))
        if (n, cfg.case, cfg.guidance) in self.fail:
            raise RuntimeError("companion uav2 never engaged")
        k = int(cfg.case[-1])
        return {"run": {"case": cfg.case, "guidance": cfg.guidance,
                        "personality": cfg.personality, "wind": None, "duration_s": 70.0,
                        "t0_sim_s": 9.0, "wall_s": 40.0, "sim_rate": 4.0, "ts_s": 0.5},
                "metrics": m(orbit_distance_m=float(k * 10 + n),
                             out_of_comm=[n, k, n - 1 if cfg.guidance == "nmpc" else 0]),
                "companions": {}, "files": {}}


@pytest.fixture()
def fleet(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> Fleet:
    from companion.params import default_params_path

    f = Fleet()
    monkeypatch.setattr(mission_cmd, "fly_one", f)
    monkeypatch.setattr(mission_cmd, "resolve_inputs",
                        lambda args: (default_params_path(), tmp_path / "stand-in.tbl"))
    return f


def test_all_repeat_2_flies_interleaved_runs_and_writes_medians(
        fleet: Fleet, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    fleet.fail = {(2, "case2", "lvfg")}
    root = tmp_path / "rep"
    rc = sim_cli.main(["mission", "all", "--repeat", "2", "--out", str(root), "--no-monitor",
                       "--no-plots", "--quiet"])
    assert rc == 1  # one run failed
    want = [(r, c, g) for r in (1, 2) for c in ("case1", "case2", "case3") for g in ("lvfg", "nmpc")]
    assert [(c, g) for c, g, _ in fleet.flown] == [(c, g) for _, c, g in want]
    assert [d for _, _, d in fleet.flown] == [root / f"run{r}" / f"{c}-{g}" for r, c, g in want]
    cap = capsys.readouterr()
    assert f"=== run 2/2 case1 NMPC (ardupilot) -> {root / 'run2' / 'case1-nmpc'}" in cap.out
    assert "case2 lvfg run 2 failed: companion uav2 never engaged" in cap.err
    assert "failed runs: run2/case2-lvfg" in cap.err
    md = (root / "table2.md").read_text()
    assert "2 runs of each" in md
    assert "| runs finished | 2 of 2 | 2 of 2 | 1 of 2 (1 failed) | 2 of 2 |" in md
    # case1 NMPC: orbit distance 11, 12 -> 11.50; counts [1,1,0], [2,1,1]
    assert "11.50 [11.00-12.00] (5.11)" in md
    assert "1.5/1 (0.5) [1-2/1-1 (0-1)], both out in 1 of 2 runs (1/1 (0))" in md
    assert "- case1 NMPC: 1/1 (0), 2/1 (1)" in md and "- case2 LVFG: 1/2 (0), failed" in md
    doc = json.loads((root / "table2.json").read_text())
    assert doc["repeat"] == 2
    runs = doc["runs"]["case2-lvfg"]
    assert runs[0]["metrics"]["orbit_distance_m"] == 21.0 and "companion uav2" in runs[1]["failed"]
    assert doc["medians"]["case2-lvfg"]["finished"] == 1
    assert doc["medians"]["case1-nmpc"]["figures"]["orbit_distance_m"] == {
        "median": 11.5, "low": 11.0, "high": 12.0, "n": 2}
    assert doc["medians"]["case1-nmpc"]["out_of_comm"]["both_out_runs"] == 1


def test_all_guidance_nmpc_repeats_only_the_nmpc_runs(fleet: Fleet, tmp_path: Path) -> None:
    root = tmp_path / "nmpc"
    assert sim_cli.main(["mission", "all", "--guidance", "nmpc", "--repeat", "3", "--out",
                         str(root), "--no-monitor", "--quiet"]) == 0
    assert [(c, g) for c, g, _ in fleet.flown] == [
        (c, "nmpc") for _ in range(3) for c in ("case1", "case2", "case3")]
    md = (root / "table2.md").read_text()
    assert "| metric | C1 NMPC (paper) | C2 NMPC (paper) | C3 NMPC (paper) |" in md
    assert "LVFG" not in md


def test_one_case_repeated(fleet: Fleet, tmp_path: Path) -> None:
    root = tmp_path / "c3"
    assert sim_cli.main(["mission", "case3", "--repeat", "2", "--out", str(root),
                         "--no-monitor", "--quiet"]) == 0
    assert fleet.flown == [("case3", "nmpc", root / "run1" / "case3-nmpc"),
                           ("case3", "nmpc", root / "run2" / "case3-nmpc")]
    assert set(json.loads((root / "table2.json").read_text())["medians"]) == {"case3-nmpc"}


def test_each_run_of_a_set_takes_its_own_monitor_picture(fleet: Fleet, tmp_path: Path) -> None:
    root = tmp_path / "shots"
    assert sim_cli.main(["mission", "case1", "--repeat", "2", "--out", str(root), "--quiet",
                         "--monitor-shot", str(tmp_path / "pics" / "monitor.png")]) == 0
    assert fleet.shots == [root / "run1" / "case1-nmpc" / "monitor.png",
                           root / "run2" / "case1-nmpc" / "monitor.png"]


def test_all_once_writes_todays_table(fleet: Fleet, tmp_path: Path) -> None:
    root = tmp_path / "once"
    assert sim_cli.main(["mission", "all", "--out", str(root), "--no-monitor", "--quiet"]) == 0
    assert [d for _, _, d in fleet.flown] == [root / f"{c}-{g}" for c in mission_cmd.CASES
                                               for g in ("lvfg", "nmpc")]  # no runN folders
    doc = json.loads((root / "table2.json").read_text())  # today's layout: case-law -> metrics
    assert set(doc) == {f"{c}-{g}" for c in mission_cmd.CASES for g in ("lvfg", "nmpc")}
    assert doc["case1-nmpc"]["orbit_distance_m"] == 11.0 and doc["case1-nmpc"]["out_of_comm"] == [1, 1, 0]
    first = {(k.split("-")[0], k.split("-")[1]): v for k, v in doc.items()}
    assert (root / "table2.md").read_text() == (
        "SITL Table II (ardupilot, JSBSim + autopilot emulator, separate processes); this "
        "project's figure first, the paper's in brackets\n\n" + table2_side_by_side(first))


def test_a_route_file_cannot_be_repeated(fleet: Fleet, tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    route = tmp_path / "r.csv"
    route.write_text("t_s,x_m,y_m\n0,0,0\n10,50,0\n")
    assert sim_cli.main(["mission", str(route), "--repeat", "2"]) == 2
    assert "need a built-in case (case1, case2, case3) or 'all'" in capsys.readouterr().err
    assert fleet.flown == []


def test_ctrl_c_keeps_the_table_of_the_finished_runs(fleet: Fleet, tmp_path: Path,
                                                     monkeypatch: pytest.MonkeyPatch,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    def interrupted(cfg: Any, plots: bool) -> dict[str, Any]:
        if len(fleet.flown) == 2:
            raise KeyboardInterrupt
        return fleet(cfg, plots)

    monkeypatch.setattr(mission_cmd, "fly_one", interrupted)
    root = tmp_path / "ctrlc"
    assert sim_cli.main(["mission", "all", "--guidance", "nmpc", "--repeat", "2", "--out",
                         str(root), "--no-monitor", "--quiet"]) == 130
    assert "table2.md has the runs that finished" in capsys.readouterr().err
    doc = json.loads((root / "table2.json").read_text())
    assert set(doc["medians"]) == {"case1-nmpc", "case2-nmpc"}  # case3 never started
    assert doc["medians"]["case1-nmpc"]["finished"] == 1
