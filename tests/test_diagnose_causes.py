"""sim.diagnose: the cause of each out-of-communication sample, on synthetic data (a simple
visibility rule) and against the exact LOS test on the default map."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from sim.diagnose import CAUSES, classify, markdown_line, summarise
from sim.kinematic import SimResult

ROOT = Path(__file__).resolve().parent.parent
CX, CY, H = 500.0, 300.0, 60.0


def _result(xyz: list[list[float]], convoy: tuple[float, float] = (CX, CY),
            climb_m_s: float = 0.0) -> SimResult:
    """One sample per row of xyz for UAV 0; UAV 1 sits on the orbit, in communication."""
    n_t = len(xyz)
    states = np.zeros((2, n_t, 8))
    states[:, :, 5] = 20.0
    states[:, :, 4] = math.asin(climb_m_s / 20.0)
    states[0, :, :3] = xyz
    states[1, :, :3] = [CX - 45.0, CY, H]
    return SimResult(
        t_s=0.5 * np.arange(n_t), convoy_xy_m=np.tile(convoy, (n_t, 1)), states=states,
        commands=np.zeros((2, n_t, 3)), orbit_centre_xy_m=np.tile([CX, CY], (n_t, 1)),
        orbit_height_m=np.full(n_t, H), orbit_valid=np.ones(n_t, bool),
        status=[["ok"] * n_t] * 2, solve_time_s=np.zeros((2, n_t)), fine_xyz_m=states[:, :, :3])


def _rule(min_z: float = 50.0, max_r: float = 60.0):
    """Synthetic visibility: at least min_z high and within max_r horizontally of the convoy."""
    def vis(convoy: np.ndarray, pts: np.ndarray) -> np.ndarray:
        r = np.hypot(pts[:, 0] - convoy[0], pts[:, 1] - convoy[1])
        return (pts[:, 2] >= min_z) & (r <= max_r)
    return vis


def _vis(res: SimResult, rule) -> np.ndarray:
    h = 2.0
    return np.array([[bool(rule(np.array([*res.convoy_xy_m[k], h]), res.states[j, k:k + 1, :3])[0])
                      for k in range(res.t_s.size)] for j in range(2)])


def test_each_cause_from_its_own_counterfactual(params) -> None:
    rule = _rule()
    res = _result([
        [CX + 45.0, CY, 60.0],   # on the orbit: in communication (not listed)
        [CX + 45.0, CY, 30.0],   # 30 m below, on the circle: climb lag
        [CX + 75.0, CY, 60.0],   # on height, 30 m outside: horizontal
        [CX + 75.0, CY, 30.0],   # both wrong, each alone not enough
    ])
    vis = _vis(res, rule)
    assert vis[0].tolist() == [True, False, False, False] and vis[1].all()
    got = classify(res, params, vis, rule)
    assert [(s.uav, s.t_s, s.cause) for s in got] == [
        (0, 0.5, "climb_lag"), (0, 1.0, "horizontal"), (0, 1.5, "height_and_horizontal")]
    assert got[0].dz_m == pytest.approx(-30.0) and got[1].dr_m == pytest.approx(30.0)
    assert got[0].ring_visible == 1.0 and got[0].flags == ()


def test_table_orbit_out_of_comm_is_not_a_tracking_error(params) -> None:
    # the orbit is flown at 40 m where nothing below 50 m is visible: table error, not tracking
    rule = _rule()
    res = _result([[CX + 45.0, CY, 40.0]])
    res.orbit_height_m[:] = 40.0
    got = classify(res, params, _vis(res, rule), rule)
    assert [s.cause for s in got] == ["table"] and got[0].ring_visible == 0.0
    # the flown (table) orbit, not the scored (exact) one, decides
    res2 = _result([[CX + 45.0, CY, 40.0]])
    got2 = classify(res2, params, _vis(res2, rule), rule, flown_centre_xy_m=res2.orbit_centre_xy_m,
                    flown_height_m=np.array([40.0]))
    assert got2[0].cause == "table" and got2[0].table_minus_exact_height_m == pytest.approx(-20.0)


def test_too_high_and_marginal(params) -> None:
    rule = _rule(min_z=0.0, max_r=60.0)

    def ranged(convoy: np.ndarray, pts: np.ndarray) -> np.ndarray:  # plus a 100 m ceiling
        return rule(convoy, pts) & (pts[:, 2] <= 100.0)

    res = _result([[CX + 45.0, CY, 100.5], [CX + 45.0, CY, 130.0]])
    got = classify(res, params, _vis(res, ranged), ranged)
    assert [s.cause for s in got] == ["too_high", "too_high"]
    assert "marginal" in got[0].flags and "marginal" not in got[1].flags


def _ticks(convoy_xy, orbit0, age=0.2, t=(0.0, 0.5), cmd=True):
    out = []
    for tt in t:
        rec = {"t": tt, "state": "engaged", "track_age_s": age, "convoy": list(convoy_xy),
               "orbit0": list(orbit0)}
        if cmd:
            rec["cmd"] = [20.0, 0.4, 2.0]
            rec["sent"] = [{"kind": "change_altitude", "climb_m_s": 3.5}]
        out.append(rec)
    return out


def test_prediction_needs_a_wrong_prediction_and_a_wrong_orbit(params) -> None:
    rule = _rule()
    res = _result([[CX + 45.0, CY, 30.0]])  # below: out
    vis = _vis(res, rule)
    far = (CX + 200.0, CY)
    # the companion predicted the convoy 200 m off and flew to an orbit there: prediction
    bad = [_ticks(far, (CX + 200.0, CY, 60.0)), _ticks((CX, CY), (CX, CY, H))]
    got = classify(res, params, vis, rule, ticks=bad, convoy_at=lambda t: (CX, CY))
    assert got[0].cause == "prediction" and "prediction_error" in got[0].flags
    assert got[0].convoy_pred_err_m == pytest.approx(200.0)
    assert got[0].climb_cmd_m_s == pytest.approx(3.5) and got[0].tick_phase_s == pytest.approx(0.0)
    # right prediction, same out-of-comm orbit0: not blamed on the prediction
    ok = [_ticks((CX, CY), (CX + 200.0, CY, 60.0)), _ticks((CX, CY), (CX, CY, H))]
    got = classify(res, params, vis, rule, ticks=ok, convoy_at=lambda t: (CX, CY))
    assert got[0].cause == "climb_lag" and "prediction_error" not in got[0].flags


def test_timing_flags(params) -> None:
    rule = _rule()
    res = _result([[CX + 45.0, CY, 30.0], [CX + 45.0, CY, 30.0]])
    vis = _vis(res, rule)
    stale = _ticks((CX, CY), (CX, CY, H), age=3.0, t=(-2.0, 0.4))  # a 2.4 s gap, old track
    idle = _ticks((CX, CY), (CX, CY, H), cmd=False)
    got = classify(res, params, vis, rule, ticks=[stale, idle], convoy_at=lambda t: (CX, CY))
    assert {"late_tick", "stale_track"} <= set(got[1].flags)  # the tick at 0.4 s
    assert "late_tick" not in got[0].flags and "stale_track" in got[0].flags
    assert got[1].tick_phase_s == pytest.approx(0.1)  # sample 0.5 s, tick in force 0.4 s
    vis2 = vis.copy()
    vis2[1] = False
    got2 = classify(res, params, vis2, rule, ticks=[stale, idle], convoy_at=lambda t: (CX, CY))
    assert all("not_commanding" in s.flags for s in got2 if s.uav == 1)


def test_summary_counts_and_markdown(params) -> None:
    rule = _rule()
    res = _result([[CX + 45.0, CY, 30.0], [CX + 75.0, CY, 60.0], [CX + 45.0, CY, 25.0]])
    vis = _vis(res, rule)
    vis[1, 0] = False  # UAV 2 flagged out at t = 0 though on the orbit: a metric artefact
    got = classify(res, params, vis, rule)
    sec = summarise(got, 2)
    assert sec["total"] == [3, 1]
    assert sec["causes"]["sample_mismatch"]["per_uav"] == [0, 1]
    assert sec["causes"]["climb_lag"]["per_uav"] == [2, 0]
    assert sec["causes"]["horizontal"]["per_uav"] == [1, 0]
    assert sec["causes"]["climb_lag"]["dz_m"]["min"] == pytest.approx(-35.0)
    assert set(sec["causes"]) <= set(CAUSES) and len(sec["samples"]) == 4
    line = markdown_line(sec)
    assert "climb lag) 2/0, dz -35..-30 m" in line and "horizontally 1/0, dr +30..+30 m" in line
    assert markdown_line(summarise([], 2)) == "- out-of-communication causes: none out"


def test_rejects_mismatched_shapes(params) -> None:
    res = _result([[CX, CY, 60.0]])
    with pytest.raises(ValueError, match="does not match"):
        classify(res, params, np.ones((2, 3), bool), _rule())


@pytest.fixture(scope="module")
def umap():
    from gcs_bridge.urban import load_default_map

    return load_default_map()


def test_against_the_exact_los_test_on_the_map(params, umap) -> None:
    from gcs_bridge.feasible import exact_visible
    from sim.diagnose import _exact

    convoy = np.loadtxt(ROOT / "gcs_bridge/data/routes/case2.csv", delimiter=",",
                        skiprows=1)[0, 1:]
    cx, cy = float(convoy[0]), float(convoy[1])
    rd, h = params.orbit.r_d_m, 80.0
    res = _result([[cx + rd, cy, h], [cx + 400.0, cy, h], [cx + rd, cy, 400.0]],
                  convoy=(cx, cy))
    res.orbit_centre_xy_m[:] = [cx, cy]
    res.orbit_height_m[:] = h
    res.states[1, :, :3] = [cx - rd, cy, h]
    c = np.array([cx, cy, params.feasible.convoy_antenna_height_m])
    vis = np.array([exact_visible(umap, c, res.states[j, :, :3], params.feasible.r_com_max_m)
                    for j in range(2)])
    assert vis[0].tolist() == [True, False, False]  # beyond the 300 m range twice
    got = classify(res, params, vis, _exact(umap, params.feasible.r_com_max_m))
    assert [s.cause for s in got] == ["horizontal", "too_high"]
    assert got[0].dr_m == pytest.approx(400.0 - rd) and got[1].dz_m == pytest.approx(320.0)


def test_reachable_height_and_beyond_climb_limit(params) -> None:
    from sim.diagnose import reachable_height

    t = 0.5 * np.arange(5)
    h = np.array([60.0, 60.0, 120.0, 120.0, np.nan])
    z = reachable_height(t, h, 5.0, 5.0)
    np.testing.assert_allclose(z, [60.0, 60.0, 62.5, 65.0, 65.0])
    rule = _rule(min_z=100.0)  # only the new, 60 m higher orbit is in communication
    res = _result([[CX + 45.0, CY, 60.0]] * 4)
    res.orbit_height_m[:] = h[:4]
    vis = _vis(res, rule)
    vis[:, :2] = True  # (nothing visible below 100 m; the old orbit counted as in)
    got = [s for s in classify(res, params, vis, rule) if s.uav == 0]
    assert [(s.t_s, s.cause) for s in got] == [(1.0, "climb_lag"), (1.5, "climb_lag")]
    assert all("beyond_climb_limit" in s.flags for s in got)
    # a UAV that lags a slow climb the envelope could follow: no such flag
    res.orbit_height_m[:] = [100.0, 101.0, 102.0, 103.0]
    got = [s for s in classify(res, params, _vis(res, rule), rule) if s.uav == 0]
    assert got and all(s.cause == "climb_lag" and "beyond_climb_limit" not in s.flags
                       for s in got)


def test_climb_response_gain(params) -> None:
    from sim.diagnose import climb_response

    res = _result([[CX, CY, 60.0]] * 4, climb_m_s=1.5)
    ticks = [[{"t": 10.0 + 0.5 * k, "cmd": [20, 0, 0],
               "sent": [{"kind": "change_altitude", "climb_m_s": 5.0}]} for k in range(3)]
             + [{"t": 11.5, "cmd": [20, 0, 0],
                 "sent": [{"kind": "change_altitude", "climb_m_s": 0.2}]}],  # below the floor
             []]
    cr = climb_response(res, ticks, tick_offset_s=10.0)
    assert cr["gain"][0] == pytest.approx(0.3) and cr["ticks"] == [3, 0]
    assert cr["gain"][1] is None


def test_report_markdown_carries_the_causes_line(params) -> None:
    from sim.report import markdown

    rule = _rule()
    res = _result([[CX + 45.0, CY, 30.0]])
    sec = summarise(classify(res, params, _vis(res, rule), rule), 2)
    sec["climb_response"] = {"gain": [0.25, 0.5], "ticks": [10, 10], "min_ask_m_s": 1.0}
    doc = {"run": {"case": "case1", "guidance": "nmpc", "personality": "ardupilot",
                   "duration_s": 70.0, "t0_sim_s": 16.0, "wall_s": 30.0, "sim_rate": 4.0,
                   "ts_s": 0.5},
           "metrics": {"out_of_comm": [1, 0, 0], "out_of_comm_causes": sec}}
    md = markdown(doc)
    assert "- out-of-communication causes (UAV1/UAV2): UAV below the orbit height (climb lag) " \
           "1/0, dz -30..-30 m" in md
    assert "climb flown / asked (gain) 0.25/0.50" in md


def test_cli_rejections(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import json

    from sim.diagnose import main

    assert main(["kinematic", "case1", "--table", str(tmp_path / "none.tbl")]) == 2
    assert "no table" in capsys.readouterr().err
    assert main(["mission", str(tmp_path)]) == 2
    assert "no " in capsys.readouterr().err
    (tmp_path / "metrics.json").write_text(json.dumps({"metrics": {"out_of_comm": [0, 0, 0]}}))
    assert main(["mission", str(tmp_path)]) == 2
    assert "has no out_of_comm_causes" in capsys.readouterr().err
    sec = summarise([], 2)
    (tmp_path / "metrics.json").write_text(json.dumps(
        {"metrics": {"out_of_comm": [0, 0, 0], "out_of_comm_causes": sec}}))
    assert main(["mission", str(tmp_path)]) == 0
    assert "none out" in capsys.readouterr().out
