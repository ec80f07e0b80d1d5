"""``relay-gcs tables build/check`` on a small part of the real map, and the board import."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from companion.orbit_table import OrbitTable, write_table
from gcs_bridge.cli import main as gcs_main

AREA = "400,250,490,330"  # 90 m x 80 m of Delfshaven: one tile


@pytest.fixture(scope="module")
def real_table(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "small.tbl"
    rc = gcs_main(["tables", "build", "--out", str(out), "--area", AREA, "--workers", "1",
                   "--no-progress"])
    assert rc == 0
    return out


def test_build_writes_a_valid_table_for_the_real_map(real_table):
    from companion.orbit_table import table_params_hash
    from companion.params import load_default_params
    from gcs_bridge.orbit import desired_orbits
    from gcs_bridge.urban import load_default_map

    umap, params = load_default_map(), load_default_params()
    with OrbitTable.load(real_table, umap.map_hash, table_params_hash(params)) as t:
        assert t.bounds_m == (400.0, 250.0, 490.0, 330.0)
        assert t.height_inflate_std == params.tables.height_inflate_std
        # the map's WGS84 origin travels with the table (relay-companion run reads it)
        o = t.header["meta"]["origin"]
        assert (o["lat_deg"], o["lon_deg"]) == (umap.origin.lat_deg, umap.origin.lon_deg)
        # no valid cell inside a building
        _, ok = t.to_grid()
        xs, ys = t.grid.node_xy()
        gx, gy = np.meshgrid(xs, ys)
        nodes = np.column_stack([gx.ravel(), gy.ravel()])
        assert not ok.ravel()[umap.building_at(nodes) >= 0].any()
        assert 0.3 < ok.mean() < 1.0
        # at the training nodes the GP is close to the exact orbits it was trained on
        tn = nodes[(nodes[:, 0] % 4 == 0) & (nodes[:, 1] % 4 == 2)]
        ex = desired_orbits(umap, tn, params)
        look = t.lookup(tn)
        both = ex.ok & look.valid
        raw, _, _ = t.lookup_raw(tn[both])
        assert both.sum() > 100
        assert np.median(np.abs(raw[:, 2] - ex.height_m[both])) < 2.0
        assert np.all(look.height_m[both] >= raw[:, 2])


def test_check_json(real_table, capsys):
    capsys.readouterr()
    rc = gcs_main(["tables", "check", str(real_table), "--n", "40", "--json", "--workers", "1"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out["n_positions"] == 40 and out["n_compared"] > 10
    for key in ("height_rmse_m", "centre_rmse_m", "height_p95_m", "centre_p95_m"):
        assert np.isfinite(out[key]) and out[key] >= 0
    for key in ("feasible_fraction", "feasible_fraction_exact_orbits", "coverage"):
        assert 0.0 <= out[key] <= 1.0
    # the exact orbits are feasible by construction: the check's own baseline
    assert out["feasible_fraction_exact_orbits"] > 0.9


def test_check_text_and_inflate_override(real_table, capsys):
    capsys.readouterr()
    assert gcs_main(["tables", "check", str(real_table), "--n", "20", "--inflate", "0",
                     "--workers", "1"]) == 0
    text = capsys.readouterr().out
    assert "height RMSE (GP mean)" in text and "truly feasible, looked-up height (k=0)" in text


def test_check_refuses_other_map_and_params(tmp_path, real_table, capsys):
    from companion.orbit_table import GridSpec

    g = GridSpec(0.0, 0.0, 1.0, 4, 4)
    z = np.zeros((4, 4))
    other = write_table(tmp_path / "other.tbl", grid=g, centre_offset_m=np.zeros((4, 4, 2)),
                        height_m=z + 50, height_std_m=z, valid=z > -1, map_hash="f" * 64,
                        params_hash="e" * 64, height_inflate_std=1.0)
    capsys.readouterr()
    assert gcs_main(["tables", "check", str(other), "--n", "5"]) == 2
    assert "built for another map" in capsys.readouterr().err
    p = tmp_path / "p.toml"
    from companion.params import default_params_path

    p.write_text(default_params_path().read_text().replace("r_d_m = 45.0", "r_d_m = 50.0"))
    assert gcs_main(["tables", "check", str(real_table), "--params", str(p), "--n", "5"]) == 2
    assert "built with other parameters" in capsys.readouterr().err


def test_cli_errors(tmp_path, capsys):
    assert gcs_main(["tables", "check", str(tmp_path / "none.tbl")]) == 2
    assert "cannot open orbit table" in capsys.readouterr().err
    assert gcs_main(["tables", "build", "--out", str(tmp_path / "x.tbl"), "--area",
                     "5000,5000,5100,5100", "--no-progress"]) == 2
    assert "does not overlap the map" in capsys.readouterr().err
    assert gcs_main(["tables", "build", "--out", str(tmp_path / "x.tbl"), "--map",
                     str(tmp_path / "nomap.geojson")]) == 2
    assert "relay-gcs tables build:" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        gcs_main(["tables", "build", "--out", "x", "--area", "1,2,3"])
    with pytest.raises(SystemExit):
        gcs_main(["tables", "build", "--out", "x", "--workers", "0"])
    assert not (tmp_path / "x.tbl").exists()


def test_board_side_imports_no_gp_trainer():
    code = ("import sys, companion.orbit_table; "
            "bad = [m for m in ('sklearn', 'shapely', 'dask', 'distributed', 'gcs_bridge') "
            "if m in sys.modules]; print(bad); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr


def test_check_along_a_route(real_table, capsys, tmp_path):
    route = tmp_path / "r.csv"
    route.write_text("t_s,x_m,y_m\n0,405,300\n10,480,300\n")  # through the table's area
    capsys.readouterr()
    assert gcs_main(["tables", "check", str(real_table), "--route", str(route),
                     "--route-step-s", "0.5", "--json", "--workers", "1"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["route"] == str(route) and out["n_positions"] == 21
    # built-in route mostly outside this small table: nothing made up, JSON stays valid
    assert gcs_main(["tables", "check", str(real_table), "--route", "case2", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["n_table_valid"] <= out["n_positions"]
    assert gcs_main(["tables", "check", str(real_table), "--route", "nosuchroute"]) == 2
    assert "no built-in route" in capsys.readouterr().err


def test_build_on_dask_equals_local(real_table, tmp_path):
    from distributed import LocalCluster

    out = tmp_path / "dask.tbl"
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, protocol="tcp",
                      host="127.0.0.1", dashboard_address=None) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        rc = gcs_main(["tables", "build", "--out", str(out), "--area", AREA,
                       "--dask", cluster.scheduler_address, "--no-progress"])
    assert rc == 0
    with OrbitTable.load(out) as a, OrbitTable.load(real_table) as b:
        assert a.header["data_sha256"] == b.header["data_sha256"]


def test_kernel_options_reach_the_header(real_table, tmp_path):
    from gcs_bridge.tables_gp import KERNEL_CENTRE, KERNEL_HEIGHT

    with OrbitTable.load(real_table) as t:
        assert (t.header["gp"]["kernel_height"], t.header["gp"]["kernel_centre"]) == (
            KERNEL_HEIGHT, KERNEL_CENTRE)
    out = tmp_path / "rbf.tbl"
    assert gcs_main(["tables", "build", "--out", str(out), "--area", "400,250,440,290",
                     "--workers", "1", "--no-progress", "--kernel-height", "rbf",
                     "--kernel-centre", "matern25"]) == 0
    with OrbitTable.load(out) as t:
        assert (t.header["gp"]["kernel_height"], t.header["gp"]["kernel_centre"]) == (
            "rbf", "matern25")
    with pytest.raises(SystemExit):  # an unknown kernel is refused before anything is built
        gcs_main(["tables", "build", "--out", str(tmp_path / "x.tbl"), "--kernel-height", "sq"])
    assert not (tmp_path / "x.tbl").exists()
