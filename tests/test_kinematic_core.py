"""Kinematic backend, routes, Table II metrics, the relay-sim run/table commands, and the
golden closed-loop run (regenerate with REGEN_GOLDEN=1 only when a change is intended)."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from companion.datatypes import OrbitLookup
from companion.lvfg import Lvfg
from companion.nmpc import Nmpc
from sim.kinematic import (
    CachedOrbitSource,
    ConvoyRoute,
    SimResult,
    SyntheticOrbitSource,
    initial_states,
    run_closed_loop,
    straight_route,
)
from sim.metrics import table2_row

ROOT = Path(__file__).resolve().parent.parent
GOLDEN = ROOT / "tests" / "golden" / "kinematic_nmpc_20s.npz"


@pytest.fixture(scope="module")
def umap():
    from gcs_bridge.urban import load_default_map

    return load_default_map()


@pytest.mark.parametrize(("case", "duration"), [("case1", 70.0), ("case2", 45.0), ("case3", 40.0)])
def test_routes_are_street_level_and_realistic(umap, case, duration) -> None:
    path = ROOT / "gcs_bridge" / "data" / "routes" / f"{case}.csv"
    assert path.read_text().splitlines()[0] == "t_s,x_m,y_m"
    a = np.loadtxt(path, delimiter=",", skiprows=1)
    assert a[0, 0] == 0.0 and a[-1, 0] == pytest.approx(duration)
    speed = np.hypot(*np.diff(a[:, 1:], axis=0).T) / np.diff(a[:, 0])
    assert 5.0 <= speed.mean() <= 10.0 and speed.max() <= 12.0
    assert not np.any(umap.building_at(a[:, 1:]) >= 0), "a route point is inside a building"
    x0, y0, x1, y1 = umap.bounds
    assert np.all((a[:, 1] > x0) & (a[:, 1] < x1) & (a[:, 2] > y0) & (a[:, 2] < y1))


def test_route_validation() -> None:
    with pytest.raises(ValueError):
        ConvoyRoute(np.array([0.0, 0.0]), np.zeros((2, 2)))
    with pytest.raises(ValueError):
        ConvoyRoute(np.array([0.0]), np.zeros((1, 2)))
    r = straight_route(5.0, 10.0)
    np.testing.assert_allclose(r.at(np.array([2.0, 99.0])), [[10.0, 0.0], [50.0, 0.0]])


def test_cached_orbit_source_asks_once_per_position() -> None:
    calls = []

    class Src:
        def lookup(self, xy):
            calls.append(len(xy))
            return SyntheticOrbitSource(50.0).lookup(xy)

    c = CachedOrbitSource(Src())
    xy = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 0.0]])
    a = c.lookup(xy)
    b = c.lookup(xy[::-1])
    assert calls == [2] and c.misses == 2 and c.hits == 4
    np.testing.assert_allclose(a.centre_xy_m[::-1], b.centre_xy_m)


def _result(states, cmds, centre, height, convoy) -> SimResult:
    n_t = states.shape[1]
    return SimResult(
        t_s=0.5 * np.arange(n_t), convoy_xy_m=convoy, states=states, commands=cmds,
        orbit_centre_xy_m=centre, orbit_height_m=height, orbit_valid=np.ones(n_t, bool),
        status=[["ok"] * n_t] * 2, solve_time_s=np.zeros((2, n_t)), fine_xyz_m=states[:, :, :3],
    )


def test_metrics_by_hand(params, umap) -> None:
    n_t = 5
    cx, cy = 500.0, 330.0
    states = np.zeros((2, n_t, 8))
    states[0, :, :3] = [cx + 50.0, cy, 70.0]  # 5 m outside the orbit, 10 m too high
    states[1, :, :3] = [cx, cy + 45.0, 60.0]  # on the orbit, 90 deg round (error 90 deg)
    cmds = np.zeros((2, n_t, 3))
    cmds[..., 0] = params.uav.v0_m_s + 2.0
    cmds[..., 1] = 0.4
    cmds[..., 2] = -0.1
    convoy = np.tile([cx, cy], (n_t, 1))
    res = _result(states, cmds, np.tile([cx, cy], (n_t, 1)), np.full(n_t, 60.0), convoy)
    vis = np.ones((2, n_t), bool)
    vis[0, 1:3] = False
    vis[1, 2:4] = False
    m = table2_row(res, umap, params, visible=vis)
    assert m["orbit_distance_m"] == pytest.approx(2.5)
    assert m["height_m"] == pytest.approx(5.0)
    assert m["angular_separation_deg"] == pytest.approx(90.0)
    ts = params.nmpc.ts_s
    assert m["u_v_effort_m"] == pytest.approx(2.0 * ts * (n_t - 1))
    assert m["u_chi_effort_rad"] == pytest.approx(0.4 * ts * (n_t - 1))
    assert m["u_gamma_effort_rad"] == pytest.approx(0.1 * ts * (n_t - 1))
    assert m["out_of_comm"] == [2, 2, 1]


def test_out_of_comm_uses_the_exact_los_test(params, umap) -> None:
    from gcs_bridge.feasible import exact_visible

    # a street point (a route sample), a UAV straight above it and one far beyond range
    convoy = np.loadtxt(ROOT / "gcs_bridge/data/routes/case2.csv", delimiter=",", skiprows=1)[0, 1:]
    states = np.zeros((2, 3, 8))
    states[0, :, :3] = [convoy[0], convoy[1], 80.0]
    states[1, :, :3] = [convoy[0] + 400.0, convoy[1], 80.0]
    res = _result(states, np.zeros((2, 3, 3)), np.tile(convoy, (3, 1)), np.full(3, 80.0), np.tile(convoy, (3, 1)))
    m = table2_row(res, umap, params)
    c = np.array([convoy[0], convoy[1], params.feasible.convoy_antenna_height_m])
    expect = ~exact_visible(umap, c, states[:, 0, :3], params.feasible.r_com_max_m)
    assert expect.tolist() == [False, True]
    assert m["out_of_comm"] == [0, 3, 0]


def _golden_run(params):
    route = straight_route(6.0, 20.0, heading_rad=0.3)
    src = SyntheticOrbitSource(60.0, offset_xy_m=(8.0, -4.0), height_step_m=12.0, step_x_m=60.0)
    x0 = initial_states(np.array([0.0, 0.0]), 55.0, 50.0, 19.0, (0.2, 2.9))
    return run_closed_loop([Nmpc(params, backend="interpreted"), Nmpc(params, backend="interpreted")],
                           route, src, params, x0=x0)


def test_golden_closed_loop_run_reproduces(params) -> None:
    res = _golden_run(params)
    if os.environ.get("REGEN_GOLDEN") == "1":
        GOLDEN.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(GOLDEN, states=res.states, commands=res.commands)
        pytest.skip(f"golden file regenerated: {GOLDEN}")
    if not GOLDEN.is_file():
        pytest.fail(f"{GOLDEN} is missing: run with REGEN_GOLDEN=1 once")
    g = np.load(GOLDEN)
    assert res.states.shape == g["states"].shape
    np.testing.assert_allclose(res.states[..., :3], g["states"][..., :3], atol=0.05)  # metres
    np.testing.assert_allclose(res.commands, g["commands"], atol=5e-3)
    assert all(s == "ok" for s in res.status[0] + res.status[1])


def test_loop_rejects_bad_setups(params) -> None:
    route = straight_route(0.0, 5.0)
    with pytest.raises(ValueError, match="whole number"):
        run_closed_loop([Lvfg(params)], route, SyntheticOrbitSource(), params, dt_s=0.03)
    with pytest.raises(ValueError, match="initial states"):
        run_closed_loop([Lvfg(params), Lvfg(params)], route, SyntheticOrbitSource(), params,
                        x0=[np.zeros(8)])
    with pytest.raises(ValueError, match="horizon"):
        run_closed_loop([Lvfg(params), Lvfg(params, horizon=3)], route, SyntheticOrbitSource(), params)
    with pytest.raises(ValueError, match="no valid orbit"):
        run_closed_loop([Lvfg(params)], route, SyntheticOrbitSource(invalid_x_m=-1.0), params)


def test_invalid_orbits_mid_run_do_not_crash(params) -> None:
    route = straight_route(8.0, 10.0)
    res = run_closed_loop([Nmpc(params, backend="interpreted"), Lvfg(params)], route,
                          SyntheticOrbitSource(invalid_x_m=40.0), params)
    assert "no_orbit" in res.status[0] and "no_orbit" in res.status[1]
    assert np.all(np.isfinite(res.states))


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "sim.cli", *args], capture_output=True, text=True,
                          cwd=ROOT, timeout=300, check=False)


def test_relay_sim_run_json_on_the_real_map(tmp_path) -> None:
    p = _cli("run", "case3", "--guidance", "lvfg", "--orbits", "exact", "--json", "--plots", str(tmp_path))
    assert p.returncode == 0, p.stderr
    doc = json.loads(p.stdout)
    m = doc["metrics"]
    assert doc["orbits"] == "exact" and m["samples"] == 81
    assert math.isfinite(m["orbit_distance_m"]) and len(m["out_of_comm"]) == 3
    assert (tmp_path / "fig8.png").stat().st_size > 10_000


def test_relay_sim_run_rejects_bad_arguments(tmp_path) -> None:
    p = _cli("run", "case3", "--orbits", "table", "--table", str(tmp_path / "none.tbl"))
    assert p.returncode == 2 and "not found" in p.stderr
    p = _cli("run", "case3", "--horizon", "0")
    assert p.returncode == 2 and "horizon" in p.stderr
    p = _cli("run", "case9")
    assert p.returncode == 2
    bad = tmp_path / "bad.toml"
    bad.write_text("[mission]\n")
    p = _cli("run", "case3", "--params", str(bad))
    assert p.returncode == 2 and "bad.toml" in p.stderr


def test_orbit_lookup_shape_is_kept(params) -> None:
    o = SyntheticOrbitSource(40.0).lookup(np.zeros((3, 2)))
    assert isinstance(o, OrbitLookup) and o.centre_xy_m.shape == (3, 2)


def test_run_case_scores_against_exact_orbits_when_flying_by_another_source(params, umap) -> None:
    from sim.scenarios import exact_orbits, run_case

    truth = exact_orbits(umap, params)
    # fly by an orbit source that is 10 m off the exact one: scored against exact, and
    # against the flown orbits separately
    class Shifted:
        def lookup(self, xy):
            o = truth.lookup(xy)
            return OrbitLookup(o.centre_xy_m + np.array([10.0, 0.0]), o.height_m, o.std_m, o.valid)

    r = run_case("case3", "lvfg", params, umap=umap, orbit_source=Shifted(), orbits_label="shifted", truth=truth)
    flown = r.metrics["vs_flown_orbits"]["orbit_distance_m"]
    assert flown < r.metrics["orbit_distance_m"]
    look = truth.lookup(r.result.convoy_xy_m)
    np.testing.assert_allclose(r.result.orbit_centre_xy_m, look.centre_xy_m)
    with pytest.raises(ValueError, match="unknown case"):
        run_case("case7", "lvfg", params, umap=umap)
    with pytest.raises(ValueError, match="guidance"):
        run_case("case3", "pid", params, umap=umap, truth=truth)


def test_relay_sim_table_nmpc_beats_lvfg_on_exact_orbits(tmp_path) -> None:
    p = _cli("table", "--orbits", "exact", "--no-plots", "--json", "--out", str(tmp_path))
    assert p.returncode == 0, p.stderr
    rows = json.loads(p.stdout)["rows"]
    assert set(rows) == {f"case{i}/{g}" for i in (1, 2, 3) for g in ("lvfg", "nmpc")} | {"case1-nfz/nmpc"}
    for i in (1, 2, 3):
        n, lv = rows[f"case{i}/nmpc"], rows[f"case{i}/lvfg"]
        assert n["orbit_distance_m"] < lv["orbit_distance_m"]
        assert n["height_m"] < lv["height_m"]
        assert sum(n["out_of_comm"][:2]) < sum(lv["out_of_comm"][:2])
        assert n["out_of_comm"][2] == 0
    assert rows["case1-nfz/nmpc"]["no_fly_min_clearance_m"] > 0
    assert (tmp_path / "table2.json").is_file()
