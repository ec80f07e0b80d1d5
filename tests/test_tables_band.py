"""The exact-near-facades layer of orbit tables (``[tables] exact_band_m``)."""

from __future__ import annotations

import dataclasses
import re

import numpy as np
import pytest

from companion.orbit_table import OrbitTable, TableError, table_params_hash
from gcs_bridge.tables import ExactOrbits, TablesError, build_from_function
from gcs_bridge.tables_band import local_spread, subdivision, upsample

BOX = (30.0, 20.0, 50.0, 40.0)  # one building
AREA = (0.0, 0.0, 80.0, 60.0)
NO_ORBIT = (52.0, 30.0)  # right next to the facade x = 50: no orbit within 1 m of it


def inside(xy):
    a, b, c, d = BOX
    return (xy[:, 0] >= a) & (xy[:, 0] <= c) & (xy[:, 1] >= b) & (xy[:, 1] <= d)


def truth(xy):
    """Smooth far from the building, a step of 20 m at x = 52.7 (a 'side street opening')."""
    x, y = xy[:, 0], xy[:, 1]
    h = 40.0 + 5.0 * np.sin(x / 19.0) * np.cos(y / 13.0) + 20.0 * (x > 52.7) * (y > 25.0)
    off = np.column_stack([3.0 * np.sin(y / 23.0), 2.0 * np.cos(x / 17.0)])
    return h, off


def orbit_fn(xy):
    h, off = truth(xy)
    ok = ~inside(xy) & (np.hypot(xy[:, 0] - NO_ORBIT[0], xy[:, 1] - NO_ORBIT[1]) > 1.0)
    return ExactOrbits(np.where(ok[:, None], xy + off, np.nan), np.where(ok, h, np.nan), ok)


def _params(band_m, step_m=0.5, grid_step_m=1.0, jump_m=0.0):
    from companion.params import load_default_params

    p = load_default_params()
    t = dataclasses.replace(p.tables, tile_size_m=80.0, tile_overlap_m=20.0,
                            grid_step_m=grid_step_m, exact_band_m=band_m, exact_step_m=step_m,
                            exact_jump_m=jump_m)
    return dataclasses.replace(p, tables=t)


@pytest.fixture(scope="module")
def tables(tmp_path_factory):
    d = tmp_path_factory.mktemp("band")
    out = {}
    for band in (0.0, 4.0):
        path = d / f"b{band:g}.tbl"
        build_from_function(orbit_fn, AREA, _params(band), path, map_hash="band-map",
                            inside_fn=inside, workers=1, progress=False, hyper_subset=150)
        out[band] = path
    return out


def _facade_dist(xy):
    a, b, c, d = BOX
    dx = np.maximum(np.maximum(a - xy[:, 0], xy[:, 0] - c), 0.0)
    dy = np.maximum(np.maximum(b - xy[:, 1], xy[:, 1] - d), 0.0)
    return np.hypot(dx, dy)


def test_band_cells_hold_the_exact_orbit_and_the_header_says_so(tables):
    with OrbitTable.load(tables[4.0], "band-map") as t:
        assert t.grid.step_m == 0.5
        band = t.header["gp"]["exact_band"]
        assert band["band_m"] == 4.0 and band["step_m"] == 0.5 and band["gp_step_m"] == 1.0
        rec, valid = t.to_grid()
        xs, ys = t.grid.node_xy()
        xy = np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 2)
    rec, valid = rec.reshape(-1, 4), valid.ravel()
    h, off = truth(xy)
    dist = _facade_dist(xy)
    near = valid & (dist > 0) & (dist < 3.5)  # inside the band by more than half a step
    assert near.sum() > 500
    assert np.allclose(rec[near, 2], h[near], atol=1e-4)
    assert np.allclose(rec[near, :2], off[near], atol=1e-4)
    assert band["n_band_cells"] >= near.sum()
    # a band cell without an orbit of its own is masked, not given the GP's value
    hole = np.hypot(xy[:, 0] - NO_ORBIT[0], xy[:, 1] - NO_ORBIT[1]) <= 0.9
    assert hole.any() and not valid[hole].any()
    # the building stays invalid
    assert not valid[inside(xy)].any()


def test_band_std_is_the_local_spread_of_the_exact_orbits(tables):
    with OrbitTable.load(tables[4.0], "band-map") as t:
        rec, valid = t.to_grid()
    h, s = rec[..., 2], rec[..., 3]
    spread = local_spread(h, valid, "max")
    xs = 0.5 * np.arange(h.shape[1])
    ys = 0.5 * np.arange(h.shape[0])
    gx, gy = np.meshgrid(xs, ys)
    d = _facade_dist(np.column_stack([gx.ravel(), gy.ravel()])).reshape(h.shape)
    near = valid & (d > 0) & (d < 3.5)
    assert np.allclose(s[near], spread[near], atol=1e-4)
    # at the step (x = 52.7, within the band) the std covers the 20 m jump
    step = near & (np.abs(gx - 52.75) < 0.3) & (gy > 32.0) & (gy < 38.0)
    assert step.any() and (s[step] >= 19.0).all()


def test_band_beats_the_gp_near_facades_and_matches_it_far_away(tables):
    rng = np.random.default_rng(3)
    q = rng.uniform((1.0, 1.0), (79.0, 59.0), (4000, 2))
    q = q[~inside(q)]
    h, _ = truth(q)
    with OrbitTable.load(tables[0.0], "band-map") as t0, OrbitTable.load(tables[4.0]) as t4:
        r0, v0, _ = t0.lookup_raw(q)
        r4, v4, _ = t4.lookup_raw(q)
        look = t4.lookup(q)
    d = _facade_dist(q)
    near = v0 & v4 & (d > 0.5) & (d < 3.0)
    far = v0 & v4 & (d > 8.0) & (np.abs(q[:, 0] - 52.7) > 3.0)
    e0 = np.sqrt(np.mean((r0[near, 2] - h[near]) ** 2))
    e4 = np.sqrt(np.mean((r4[near, 2] - h[near]) ** 2))
    assert e4 < 0.5 * e0
    # far from facades: the GP, bilinear from the 1 m grid (close to the 1 m table's)
    assert np.sqrt(np.mean((r4[far, 2] - r0[far, 2]) ** 2)) < 0.5
    # the board's lookup: mean + k std, NaN never valid
    k = t4.height_inflate_std
    assert np.allclose(look.height_m[v4], r4[v4, 2] + k * r4[v4, 3], atol=1e-3)
    assert not np.isnan(look.height_m[look.valid]).any()


def test_upsample_is_bilinear_over_valid_nodes():
    ny, nx = 4, 5
    yy, xx = np.mgrid[0:ny, 0:nx].astype(float)
    a = 2.0 * xx + 3.0 * yy
    valid = np.ones((ny, nx), dtype=bool)
    up = upsample(a, valid, 2, 2 * ny - 1, 2 * nx - 1)
    fy, fx = np.mgrid[0 : 2 * ny - 1, 0 : 2 * nx - 1] / 2.0
    assert np.allclose(up, 2.0 * fx + 3.0 * fy)
    valid[1, 1] = False
    a2 = a.copy()
    a2[1, 1] = 1e6  # an invalid node never leaks into its neighbours
    up2 = upsample(a2, valid, 2, 2 * ny - 1, 2 * nx - 1)
    assert np.isnan(up2[2, 2]) and np.nanmax(up2) < 100
    off = upsample(np.stack([a, -a], axis=-1), np.ones((ny, nx), dtype=bool), 2, 7, 9)
    assert off.shape == (7, 9, 2) and np.allclose(off[..., 1], -off[..., 0])


def test_local_spread():
    h = np.zeros((3, 3))
    h[1, 2] = 4.0
    v = np.ones((3, 3), dtype=bool)
    assert local_spread(h, v, "max")[1, 1] == 4.0
    assert local_spread(h, v, "rms")[1, 1] == pytest.approx(np.sqrt(16.0 / 8.0))
    v[1, 2] = False
    assert local_spread(h, v, "max")[1, 1] == 0.0


def test_refusals(tmp_path):
    with pytest.raises(ValueError, match="integer multiple"):
        subdivision(1.0, 0.4)
    with pytest.raises(ValueError, match="> 0"):
        subdivision(1.0, 0.0)
    with pytest.raises(TablesError, match="integer multiple"):
        build_from_function(orbit_fn, AREA, _params(3.0, step_m=0.3), tmp_path / "x.tbl",
                            map_hash="m", inside_fn=inside, progress=False)
    with pytest.raises(TablesError, match="band std"):
        build_from_function(orbit_fn, AREA, _params(3.0), tmp_path / "x.tbl", map_hash="m",
                            inside_fn=inside, progress=False, band_std="median")
    assert not (tmp_path / "x.tbl").exists()


def test_params_hash_ignores_the_band_keys_only_when_off():
    off_a, off_b = _params(0.0, 0.5), _params(0.0, 0.25)
    assert table_params_hash(off_a) == table_params_hash(off_b)
    assert table_params_hash(_params(3.0)) != table_params_hash(off_a)
    assert table_params_hash(_params(3.0)) != table_params_hash(_params(4.0))


def _refused(tmp_path, key: str, value: str) -> None:
    """The default params file with ``key = value`` is refused, naming the key."""
    from companion.params import ParamsError, default_params_path, load_params

    bad = tmp_path / "p.toml"
    bad.write_text(re.sub(rf"(?m)^{key} = \S+", f"{key} = {value}",
                          default_params_path().read_text()))
    with pytest.raises(ParamsError, match=key):
        load_params(bad)


def test_params_refuse_a_negative_band(tmp_path):
    _refused(tmp_path, "exact_band_m", "-1.0")
    _refused(tmp_path, "exact_step_m", "0.0")


def test_real_map_band_holds_desired_orbits(tmp_path):
    """On a 60 m x 60 m piece of Delfshaven: band cells equal ``desired_orbits`` there."""
    from companion.params import load_default_params
    from gcs_bridge.orbit import desired_orbits
    from gcs_bridge.tables import build_table
    from gcs_bridge.urban import load_default_map

    umap = load_default_map()
    p = load_default_params()
    p = dataclasses.replace(p, tables=dataclasses.replace(p.tables, exact_band_m=3.0))
    rep = build_table(umap, p, tmp_path / "r.tbl", area=(300.0, 200.0, 360.0, 260.0),
                      workers=1, progress=False, hyper_subset=150)
    with OrbitTable.load(rep.path, umap.map_hash, table_params_hash(p)) as t:
        info = t.header["gp"]["exact_band"]
        assert info["n_exact_ok"] > 1000
        rec, valid = t.to_grid()
        xs, ys = t.grid.node_xy()
    xy = np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 2)
    rec, valid = rec.reshape(-1, 4), valid.ravel()
    rng = np.random.default_rng(0)
    import shapely

    walls = shapely.union_all([b.polygon.boundary for b in umap.buildings])
    d = shapely.distance(walls, shapely.points(xy))
    near = np.flatnonzero(valid & (d < 2.5))
    pick = rng.choice(near, min(200, len(near)), replace=False)
    ex = desired_orbits(umap, xy[pick], p)
    assert ex.ok.all()
    assert np.allclose(rec[pick, 2], ex.height_m, atol=1e-4)
    assert np.allclose(rec[pick, :2] + xy[pick], ex.centre_xy_m, atol=1e-3)


# ------------------------------------------------------- exact orbits near orbit jumps
def test_jump_nodes_mark_both_sides_of_a_jump_dilated_by_one_node():
    from gcs_bridge.tables_band import jump_nodes

    ny, nx = 7, 9
    h = np.full((ny, nx), 40.0)
    h[:, 5:] = 52.0  # a 12 m jump between columns 4 and 5
    off = np.zeros((ny, nx, 2))
    ok = np.ones((ny, nx), dtype=bool)
    m = jump_nodes(h, off, ok, 10.0)
    assert m[:, 3:7].all() and not m[:, :3].any() and not m[:, 7:].any()
    m0 = jump_nodes(h, off, ok, 10.0, dilate=0)
    assert m0[:, 4:6].all() and not m0[:, :4].any() and not m0[:, 6:].any()
    assert not jump_nodes(h, off, ok, 12.5).any()  # under the threshold
    assert not jump_nodes(h, off, ok, 0.0).any()  # off
    # a jump of the centre offset counts too
    off2 = off.copy()
    off2[4:, :, 1] = 8.0
    assert not jump_nodes(np.full((ny, nx), 40.0), off2, ok, 5.0).any()  # height only
    m2 = jump_nodes(np.full((ny, nx), 40.0), off2, ok, 5.0, centre=True)
    assert m2[2:6].all() and not m2[:2].any() and not m2[6:].any()
    # a node without an orbit is no jump (it is masked, never compared)
    ok3 = ok.copy()
    ok3[:, 5:] = False
    h3 = np.where(ok3, h, np.nan)
    assert not jump_nodes(h3, off, ok3, 10.0).any()


def test_jump_band_holds_the_exact_orbit_away_from_facades(tables, tmp_path):
    """The 20 m step of ``truth`` at x = 52.7 runs on north of the building (y > 40),
    out of the 4 m facade band: only the jump criterion gives those cells their orbit."""
    p = _params(4.0)
    p = dataclasses.replace(p, tables=dataclasses.replace(p.tables, exact_jump_m=5.0))
    path = tmp_path / "jump.tbl"
    build_from_function(orbit_fn, AREA, p, path, map_hash="band-map", inside_fn=inside,
                        workers=1, progress=False, hyper_subset=150)
    xs = np.arange(50.0, 56.01, 0.5)
    ys = np.arange(47.0, 57.01, 0.5)
    gx, gy = np.meshgrid(xs, ys)
    q = np.column_stack([gx.ravel(), gy.ravel()])
    assert (_facade_dist(q) > 4.0).all()
    h, _ = truth(q)
    with OrbitTable.load(path, "band-map", table_params_hash(p)) as t1, \
            OrbitTable.load(tables[4.0]) as t0:
        info = t1.header["gp"]["exact_band"]
        r1, v1, _ = t1.lookup_raw(q)
        r0, v0, _ = t0.lookup_raw(q)
        with pytest.raises(TableError, match="other parameters"):
            OrbitTable.load(tables[4.0], "band-map", table_params_hash(p)).close()
    assert info["jump_m"] == 5.0 and info["n_jump_nodes"] > 0
    assert v1.all() and v0.all()
    # the exact orbit at the cells themselves (lookups at nodes), the GP blurs the step
    assert np.allclose(r1[:, 2], h, atol=1e-4)
    assert np.abs(r0[:, 2] - h).max() > 5.0
    # both sides of the step carry a std that covers it
    at_step = np.abs(q[:, 0] - 52.75) < 0.3
    assert (r1[at_step, 3] >= 19.0).all()


def test_params_refuse_a_negative_jump_and_hash_ignores_it_when_off(tmp_path):
    _refused(tmp_path, "exact_jump_m", "-2.0")
    p = _params(3.0)
    on = dataclasses.replace(p, tables=dataclasses.replace(p.tables, exact_jump_m=5.0))
    off = dataclasses.replace(p, tables=dataclasses.replace(p.tables, exact_jump_m=0.0))
    assert table_params_hash(on) != table_params_hash(off)
    # jump alone (no facade band) still puts the fine-grid keys in the hash
    p0 = _params(0.0)
    j0 = dataclasses.replace(p0, tables=dataclasses.replace(p0.tables, exact_jump_m=5.0))
    assert table_params_hash(j0) != table_params_hash(p0)
    assert table_params_hash(_params(0.0, 0.5)) == table_params_hash(_params(0.0, 0.25))


def test_a_build_waiting_for_the_band_shows_its_progress(capsys):
    """After the GP tiles' bar is full, the band's exact orbits still running get a bar of
    their own (total and count from the worker thread), and a failing job is not swallowed."""
    import threading
    from concurrent.futures import ThreadPoolExecutor

    from gcs_bridge.tables import _wait_with_progress

    counts: dict[str, int] = {}
    go = threading.Event()

    def job() -> int:
        counts["total"] = 3000
        for n in (1000, 2000, 3000):
            go.wait(0.3)
            counts["done"] = n
        return 7

    def bad() -> int:
        go.wait(0.6)
        raise RuntimeError("kernel failed")

    with ThreadPoolExecutor(2) as pool:
        fut = pool.submit(job)
        _wait_with_progress(fut, counts, "exact orbits near facades/jumps", True)
        assert fut.done() and fut.result() == 7
        err = capsys.readouterr().err
        assert "exact orbits near facades/jumps" in err and "3000/3000" in err
        fut2 = pool.submit(bad)
        _wait_with_progress(fut2, {}, "band", True)  # returns; result() raises
        with pytest.raises(RuntimeError, match="kernel failed"):
            fut2.result()
        done = pool.submit(lambda: 1)
        done.result()
        _wait_with_progress(done, counts, "quiet", True)  # already done: no bar at all
        assert "quiet" not in capsys.readouterr().err
