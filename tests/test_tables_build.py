"""GP table build: masking, tiles and seams, agreement with the GP, executors agree."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest

from companion.orbit_table import OrbitTable, table_params_hash
from gcs_bridge.tables import (
    ExactOrbits,
    TablesError,
    blend_weight,
    build_from_function,
    tile_layout,
)
from gcs_bridge.tables_gp import TileTask, fit_tile

BOXES = [(20.0, 20.0, 44.0, 52.0), (70.0, 10.0, 96.0, 30.0)]
HOLE = (120.0, 50.0, 9.0)  # no orbit within 9 m of (120, 50), outside any building
AREA = (0.0, 0.0, 140.0, 70.0)


def inside(xy):
    m = np.zeros(len(xy), dtype=bool)
    for a, b, c, d in BOXES:
        m |= (xy[:, 0] >= a) & (xy[:, 0] <= c) & (xy[:, 1] >= b) & (xy[:, 1] <= d)
    return m


def truth(xy):
    x, y = xy[:, 0], xy[:, 1]
    h = 45.0 + 8.0 * np.sin(x / 23.0) * np.cos(y / 17.0)
    off = np.column_stack([4.0 * np.sin(y / 29.0), 3.0 * np.cos(x / 31.0)])
    return h, off


CALLS: list[int] = []


def orbit_fn(xy):
    CALLS.append(len(xy))
    h, off = truth(xy)
    ok = ~inside(xy) & (np.hypot(xy[:, 0] - HOLE[0], xy[:, 1] - HOLE[1]) > HOLE[2])
    return ExactOrbits(np.where(ok[:, None], xy + off, np.nan), np.where(ok, h, np.nan), ok)


@pytest.fixture(scope="module")
def small_params():
    from companion.params import load_default_params

    p = load_default_params()
    # the GP table itself (the exact band on top of it: tests/test_tables_band.py)
    tables = dataclasses.replace(p.tables, tile_size_m=80.0, tile_overlap_m=20.0,
                                 exact_band_m=0.0, exact_jump_m=0.0)
    return dataclasses.replace(p, tables=tables)


@pytest.fixture(scope="module")
def built(tmp_path_factory, small_params):
    out = tmp_path_factory.mktemp("tb") / "syn.tbl"
    CALLS.clear()
    rep = build_from_function(orbit_fn, AREA, small_params, out, map_hash="syn-map",
                              inside_fn=inside, workers=1, progress=False, hyper_subset=150)
    return rep, out


def test_layout_covers_and_overlaps():
    tiles = tile_layout((0.0, 0.0, 300.0, 130.0), 120.0, 24.0)
    xs = sorted({(t.x0, t.x1) for t in tiles})
    assert xs[0][0] == 0.0 and xs[-1][1] == 300.0
    for (_, a1), (b0, _) in itertools.pairwise(xs):
        assert a1 - b0 >= 24.0 - 1e-9
    assert all(t.x1 - t.x0 == pytest.approx(120.0) for t in tiles)
    assert tile_layout((0.0, 0.0, 50.0, 40.0), 120.0, 24.0)[0].ramp_m == (0.0, 0.0, 0.0, 0.0)


def test_blend_weights_are_a_partition_of_unity():
    bounds = (0.0, 0.0, 300.0, 200.0)
    tiles = tile_layout(bounds, 120.0, 24.0)
    pts = np.random.default_rng(0).uniform(bounds[:2], bounds[2:], (5000, 2))
    total = np.zeros(len(pts))
    for t in tiles:
        inn = (pts[:, 0] >= t.x0) & (pts[:, 0] <= t.x1) & (pts[:, 1] >= t.y0) & (pts[:, 1] <= t.y1)
        total[inn] += blend_weight(t, pts[inn])
    assert np.allclose(total, 1.0)


def test_build_masks_and_accuracy(built):
    rep, out = built
    assert rep.n_tiles == 2 and not rep.tiles_failed
    # inside buildings: not even asked for an exact orbit
    assert sum(CALLS) == rep.n_train - int(inside(_train_nodes()).sum())
    with OrbitTable.load(out, "syn-map") as t:
        rng = np.random.default_rng(4)
        q = rng.uniform(AREA[:2], AREA[2:], (3000, 2))
        look = t.lookup(q)
        ex = orbit_fn(q)
        # never valid where there is no orbit (buildings, the hole), beyond a cell's reach
        far = _dist_to_no_orbit(q) > 2.5
        assert not (look.valid & ~ex.ok & far).any()
        assert not look.valid[inside(q)].any()
        # the cells next to masked nodes are masked too, the open street is covered
        assert look.valid[ex.ok & far].mean() > 0.97
        rec, _, _ = t.lookup_raw(q)
        both = look.valid & ex.ok
        h_err = rec[both, 2] - ex.height_m[both]
        c_err = np.linalg.norm(look.centre_xy_m[both] - ex.centre_xy_m[both], axis=1)
        assert np.sqrt(np.mean(h_err**2)) < 0.3
        assert np.sqrt(np.mean(c_err**2)) < 0.3
        assert np.all(look.height_m[both] >= rec[both, 2])  # inflated by k * std >= 0
        gp = t.header["gp"]
        assert len(gp["tiles"]) == 2
        for tile in gp["tiles"]:
            assert tile["height"]["length_scale_m"] > 0 and tile["n_train"] > 100


def _train_nodes():
    xs = np.arange(AREA[0], AREA[2] + 1e-9, 4.0)
    ys = np.arange(AREA[1], AREA[3] + 1e-9, 4.0)
    gx, gy = np.meshgrid(xs, ys)
    return np.column_stack([gx.ravel(), gy.ravel()])


def _dist_to_no_orbit(q):
    d = np.hypot(q[:, 0] - HOLE[0], q[:, 1] - HOLE[1]) - HOLE[2]
    for a, b, c, e in BOXES:
        dx = np.maximum(np.maximum(a - q[:, 0], q[:, 0] - c), 0)
        dy = np.maximum(np.maximum(b - q[:, 1], q[:, 1] - e), 0)
        d = np.minimum(d, np.hypot(dx, dy))
    return d


def test_seams_are_continuous(built):
    _, out = built
    with OrbitTable.load(out) as t:
        rec, ok = t.to_grid()
    h = rec[..., 2]
    both = ok[:, 1:] & ok[:, :-1]
    step = np.abs(np.diff(h, axis=1))[both]
    # the true field changes by at most |dh/dx| * 1 m = 8/23 m per cell
    assert step.max() < 0.5


def test_lookup_agrees_with_the_gp_at_grid_points(built):
    """Re-create tile 0's GP from the hyper-parameters the header records, condition it on
    the same training nodes and predict at grid nodes where tile 0 alone has weight."""
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import RBF, ConstantKernel, Matern, WhiteKernel

    _, out = built
    with OrbitTable.load(out) as t:
        tile = t.header["gp"]["tiles"][0]
        x0, y0, x1, y1 = tile["bounds_m"]
        nodes = _train_nodes()
        ex = orbit_fn(nodes)
        sel = ex.ok & (nodes[:, 0] >= x0) & (nodes[:, 0] <= x1)
        c = np.array([(x0 + x1) / 2, (y0 + y1) / 2])
        hp = tile["height"]
        assert hp["kernel"] == t.header["gp"]["kernel_height"]
        base = (RBF(hp["length_scale_m"], "fixed") if hp["kernel"] == "rbf"
                else Matern(hp["length_scale_m"], "fixed", nu=hp["nu"]))
        kern = ConstantKernel(hp["signal_var"], "fixed") * base \
            + WhiteKernel(hp["noise_var"], "fixed")
        gp = GaussianProcessRegressor(kern, normalize_y=True, optimizer=None)
        gp.fit(nodes[sel] - c, ex.height_m[sel])
        assert tile["n_train"] == int(sel.sum())
        # grid nodes of tile 0 away from the seam (x < 40: only tile 0 there) and valid
        gx, gy = np.meshgrid(np.arange(5.0, 40.0, 1.0), np.arange(0.0, 70.0, 1.0))
        q = np.column_stack([gx.ravel(), gy.ravel()])
        rec, valid, _ = t.lookup_raw(q)
        q, rec = q[valid], rec[valid]
        mean, std = gp.predict(q - c, return_std=True)
    assert len(q) > 1000
    assert np.allclose(rec[:, 2], mean, atol=1e-3)
    # the std is exact on a 2 m lattice and bilinear between its nodes
    assert np.allclose(rec[:, 3], std, atol=1e-3, rtol=0.05)
    assert np.median(np.abs(rec[:, 3] - std) / std) < 0.01


def test_pool_and_dask_give_the_same_table(tmp_path, small_params, built):
    from distributed import LocalCluster

    _, ref_path = built
    with OrbitTable.load(ref_path) as ref:
        ref_sha = ref.header["data_sha256"]
    pool = build_from_function(orbit_fn, AREA, small_params, tmp_path / "pool.tbl",
                               map_hash="syn-map", inside_fn=inside, workers=2,
                               progress=False, hyper_subset=150)
    assert pool.executor == "pool x2"
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, protocol="tcp",
                      host="127.0.0.1", dashboard_address=None) as cluster:
        dask = build_from_function(orbit_fn, AREA, small_params, tmp_path / "dask.tbl",
                                   map_hash="syn-map", inside_fn=inside,
                                   dask=cluster.scheduler_address, progress=False,
                                   hyper_subset=150)
    assert dask.executor.startswith("dask tcp://127.0.0.1:")
    for p in (pool.path, dask.path):
        with OrbitTable.load(p, "syn-map", table_params_hash(small_params)) as t:
            assert t.header["data_sha256"] == ref_sha
            hyp = [(x["height"], x["centre_offset"]) for x in t.header["gp"]["tiles"]]
        with OrbitTable.load(ref_path) as r:
            assert hyp == [(x["height"], x["centre_offset"]) for x in r.header["gp"]["tiles"]]


def test_dask_refusals(tmp_path, small_params):
    kw = dict(map_hash="m", inside_fn=inside, progress=False)
    with pytest.raises(TablesError, match="tcp://HOST:PORT"):
        build_from_function(orbit_fn, (0, 0, 30, 30), small_params, tmp_path / "a", dask="127.0.0.1:1", **kw)
    import socket

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nothing listens there now
    with pytest.raises(TablesError, match="cannot reach the Dask scheduler"):
        build_from_function(orbit_fn, (0, 0, 30, 30), small_params, tmp_path / "b",
                            dask=f"tcp://127.0.0.1:{port}", dask_timeout_s=1.0, **kw)


def test_build_refusals(tmp_path, small_params):
    with pytest.raises(TablesError, match="empty or invalid area"):
        build_from_function(orbit_fn, (10, 10, 10, 20), small_params, tmp_path / "a", map_hash="m")
    with pytest.raises(TablesError, match="workers"):
        build_from_function(orbit_fn, AREA, small_params, tmp_path / "a", map_hash="m", workers=0)

    def nothing(xy):
        n = len(xy)
        return ExactOrbits(np.full((n, 2), np.nan), np.full(n, np.nan), np.zeros(n, dtype=bool))

    with pytest.raises(TablesError, match="nothing to learn"):
        build_from_function(nothing, AREA, small_params, tmp_path / "a", map_hash="m", progress=False)
    assert not (tmp_path / "a").exists()


def test_tile_with_too_few_nodes_is_invalid_not_invented():
    xy = np.array([[0.0, 0.0], [4.0, 0.0], [0.0, 4.0]])
    task = TileTask(0, (0.0, 0.0), xy, np.ones(3), np.zeros((3, 2)), np.zeros((5, 2)), 4.0, 1)
    r = fit_tile(task)
    assert not r.ok and "3 training nodes" in r.reason
    assert np.isnan(r.height_m).all() and np.isnan(r.offset_m).all()


def test_sparse_tile_cells_stay_invalid(tmp_path, small_params):
    # orbits only in a small patch: the other tile has too few nodes and says so
    def patch(xy):
        ok = ((xy[:, 0] < 6.0) & (xy[:, 1] < 6.0)) | (xy[:, 0] > 100.0)
        h, off = truth(xy)
        return ExactOrbits(np.where(ok[:, None], xy + off, np.nan), np.where(ok, h, np.nan), ok)

    rep = build_from_function(patch, (0.0, 0.0, 140.0, 70.0), small_params, tmp_path / "p.tbl",
                              map_hash="m", progress=False, hyper_subset=100)
    assert rep.tiles_failed and "training nodes" in rep.tiles_failed[0]
    with OrbitTable.load(rep.path) as t:
        assert not t.lookup(np.array([[5.0, 5.0], [30.0, 30.0]])).valid.any()
        assert t.lookup(np.array([[120.0, 30.0]])).valid.all()


@pytest.mark.parametrize(("kh", "kc"), [("rbf", "rbf"), ("matern05", "matern15"),
                                       ("matern25", "matern05")])
def test_tile_kernels_are_recorded_and_reproduced(kh, kc):
    """Each kernel choice is fitted, recorded in the tile's hyper-parameters, and the tile's
    mean and std are that GP's own prediction (std exact for Matern, lattice for RBF)."""
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import RBF, ConstantKernel, Matern, WhiteKernel

    gx, gy = np.meshgrid(np.arange(0.0, 48.1, 4.0), np.arange(0.0, 40.1, 4.0))
    xy = np.column_stack([gx.ravel(), gy.ravel()])
    h, off = truth(xy)
    px, py = np.meshgrid(np.arange(2.0, 46.0, 1.0), np.arange(2.0, 38.0, 1.0))
    pred = np.column_stack([px.ravel(), py.ravel()])
    task = TileTask(0, (24.0, 20.0), xy, h, off, pred, 4.0, 3, kernel_height=kh,
                    kernel_centre=kc)
    r = fit_tile(task)
    assert r.ok
    hp, cp = r.hyper["height"], r.hyper["centre_offset"]
    assert (hp["kernel"], cp["kernel"]) == (kh, kc)
    for d, kind in ((hp, kh), (cp, kc)):
        assert d["nu"] == (None if kind == "rbf" else int(kind[-2:]) / 10)
    base = (RBF(hp["length_scale_m"], "fixed") if kh == "rbf"
            else Matern(hp["length_scale_m"], "fixed", nu=hp["nu"]))
    kern = ConstantKernel(hp["signal_var"], "fixed") * base + WhiteKernel(hp["noise_var"], "fixed")
    gp = GaussianProcessRegressor(kern, normalize_y=True, optimizer=None).fit(xy - [24.0, 20.0], h)
    mean, std = gp.predict(pred - [24.0, 20.0], return_std=True)
    assert np.allclose(r.height_m, mean, atol=1e-6)
    rel = np.abs(r.height_std_m - std) / std
    if r.hyper["height_std"].startswith("exact"):
        assert np.allclose(r.height_std_m, std, rtol=1e-6, atol=1e-9)
    else:  # the lattice, kept only where it is close to the exact std
        assert "lattice" in r.hyper["height_std"]
        assert np.percentile(rel, 99) < 0.08 and np.median(rel) < 0.02
    assert np.sqrt(np.mean((r.height_m - truth(pred)[0]) ** 2)) < 0.5


def test_unknown_kernel_is_refused(tmp_path, small_params):
    from gcs_bridge.tables_gp import make_gp

    with pytest.raises(TablesError, match="unknown GP kernel 'matern35'"):
        build_from_function(orbit_fn, AREA, small_params, tmp_path / "k.tbl", map_hash="m",
                            progress=False, kernel_centre="matern35")
    assert not (tmp_path / "k.tbl").exists()
    with pytest.raises(ValueError, match="unknown GP kernel"):
        make_gp(4.0, 80.0, 0, 0, kernel="gaussian")


def test_std_falls_back_to_exact_where_the_lattice_misses():
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import RBF, ConstantKernel, Matern, WhiteKernel

    from gcs_bridge.tables_gp import mean_and_std, predict_std

    gx, gy = np.meshgrid(np.arange(-40.0, 41.0, 4.0), np.arange(-40.0, 41.0, 4.0))
    x = np.column_stack([gx.ravel(), gy.ravel()])
    y = np.random.default_rng(1).standard_normal(len(x))  # rough data, 4 m grid
    px, py = np.meshgrid(np.arange(-40.0, 41.0), np.arange(-40.0, 41.0))
    pts = np.column_stack([px.ravel(), py.ravel()])
    # interpolating (noise ~0): the std dips to ~0 at every node, the lattice cannot follow
    interp = GaussianProcessRegressor(ConstantKernel(1.0, "fixed") * Matern(20.0, "fixed", nu=0.5)
                                      + WhiteKernel(1e-6, "fixed"), optimizer=None).fit(x, y)
    m, s, how = mean_and_std(interp, pts, 2.0, seed=0)
    assert how.startswith("exact (a 2 m lattice missed by")
    assert np.allclose(s, predict_std(interp, pts, 0.0), rtol=1e-9, atol=1e-12)
    assert np.allclose(m, interp.predict(pts), rtol=1e-9, atol=1e-12)
    # a smooth, noisy GP: the lattice stays
    smooth = GaussianProcessRegressor(ConstantKernel(1.0, "fixed") * RBF(8.0, "fixed")
                                      + WhiteKernel(0.05, "fixed"), optimizer=None).fit(x, y)
    m, s, how = mean_and_std(smooth, pts, 2.0, seed=0)
    assert how.startswith("2 m lattice")
    assert np.array_equal(s, predict_std(smooth, pts, 2.0))
    assert np.allclose(m, smooth.predict(pts), rtol=1e-9, atol=1e-12)
    assert mean_and_std(smooth, pts, 0.0, seed=0)[2] == "exact"


def test_std_lattice_matches_exact_std():
    from gcs_bridge.tables_gp import make_gp, predict_std

    rng = np.random.default_rng(2)
    x = rng.uniform(-40, 40, (150, 2))
    y = np.sin(x[:, 0] / 9.0) + 0.1 * rng.standard_normal(150)
    gp = make_gp(4.0, 80.0, 0, 0, kernel="rbf").fit(x, y)
    gx, gy = np.meshgrid(np.arange(-40.0, 41.0), np.arange(-40.0, 41.0))
    pts = np.column_stack([gx.ravel(), gy.ravel()])
    exact = gp.predict(pts, return_std=True)[1]
    lat = predict_std(gp, pts, 2.0)
    on = ((pts[:, 0] + 40) % 2 == 0) & ((pts[:, 1] + 40) % 2 == 0)
    assert np.allclose(lat[on], exact[on], rtol=1e-9)
    assert np.max(np.abs(lat - exact) / exact) < 0.1
    assert np.array_equal(predict_std(gp, pts, 0.0), exact)
