"""Orbit table file format: round trip, memory map, lookup semantics, every refusal path."""

from __future__ import annotations

import hashlib
import json
import mmap
import struct

import numpy as np
import pytest

from companion.orbit_table import (
    FORMAT_VERSION,
    MAGIC,
    GridSpec,
    OrbitTable,
    TableError,
    table_params_hash,
    write_table,
)

MAP = "a" * 64
PAR = "b" * 64


def _fields(grid: GridSpec, seed: int = 0):
    rng = np.random.default_rng(seed)
    xs, ys = grid.node_xy()
    xx, yy = np.meshgrid(xs, ys)
    off = np.stack([np.sin(xx / 9.0), np.cos(yy / 7.0)], axis=-1) * 4.0
    h = 50.0 + 10.0 * np.sin(xx / 11.0) * np.cos(yy / 5.0)
    s = rng.uniform(0.1, 2.0, xx.shape)
    valid = rng.random(xx.shape) > 0.3
    return off, h, s, valid


@pytest.fixture()
def grid() -> GridSpec:
    # deliberately not a multiple of the tile size, non-zero origin, non-unit step
    return GridSpec(origin_x_m=-20.0, origin_y_m=35.5, step_m=2.0, nx=37, ny=23)


@pytest.fixture()
def table_path(tmp_path, grid):
    off, h, s, valid = _fields(grid)
    p = write_table(tmp_path / "t.tbl", grid=grid, centre_offset_m=off, height_m=h,
                    height_std_m=s, valid=valid, map_hash=MAP, params_hash=PAR,
                    height_inflate_std=1.5, gp={"kernel": "test"}, meta={"who": "test"},
                    tile_cells=8)
    return p


def test_round_trip(table_path, grid):
    off, h, s, valid = _fields(grid)
    with OrbitTable.load(table_path, MAP, PAR) as t:
        assert t.grid == grid
        assert t.map_hash == MAP and t.params_hash == PAR
        assert t.height_inflate_std == 1.5
        assert t.header["gp"] == {"kernel": "test"} and t.header["meta"] == {"who": "test"}
        assert t.header["n_valid"] == int(valid.sum())
        rec, ok = t.to_grid()
    assert np.array_equal(ok, valid)
    want = np.stack([off[..., 0], off[..., 1], h, s], axis=-1).astype(np.float32)
    assert np.array_equal(rec[valid], want[valid].astype(np.float64))
    assert np.isnan(rec[~valid]).all()


def test_memory_mapped_and_in_memory_agree(table_path):
    xy = np.random.default_rng(3).uniform([-25, 30], [60, 85], (40, 2))
    with OrbitTable.load(table_path) as a, OrbitTable.load(table_path, mmap_file=False) as b:
        assert isinstance(a._mm, mmap.mmap) and b._mm is None
        la, lb = a.lookup(xy), b.lookup(xy)
    for u, v in zip((la.centre_xy_m, la.height_m, la.std_m), (lb.centre_xy_m, lb.height_m, lb.std_m)):
        assert np.array_equal(u, v, equal_nan=True)
    assert np.array_equal(la.valid, lb.valid)


def test_lookup_nearest_node_and_inflation(table_path, grid):
    off, h, s, valid = _fields(grid)
    i, j = np.argwhere(valid)[5]
    node = np.array([grid.origin_x_m + j * grid.step_m, grid.origin_y_m + i * grid.step_m])
    q = np.array([node, node + np.array([0.9, -0.9])])  # within half a step (1 m) of the node
    with OrbitTable.load(table_path) as t:
        r = t.lookup(q)
        assert r.valid.all()
        f32 = lambda v: float(np.float32(v))  # noqa: E731
        assert r.std_m[0] == pytest.approx(f32(s[i, j]))
        assert r.height_m[0] == pytest.approx(f32(h[i, j]) + 1.5 * f32(s[i, j]))
        assert np.allclose(r.centre_xy_m - q, [[f32(off[i, j, 0]), f32(off[i, j, 1])]] * 2)
    with OrbitTable.load(table_path, height_inflate_std=0.0) as t0:
        assert t0.lookup(node).height_m[0] == pytest.approx(f32(h[i, j]))


def test_lookup_invalid_positions(table_path, grid):
    valid = _fields(grid)[3]
    i, j = np.argwhere(~valid)[0]
    masked = [grid.origin_x_m + j * grid.step_m, grid.origin_y_m + i * grid.step_m]
    x_max = grid.origin_x_m + (grid.nx - 1) * grid.step_m
    q = np.array([
        masked,
        [grid.origin_x_m - 1.01, 40.0],  # just over half a step west of the grid
        [x_max + 1.01, 40.0],
        [0.0, grid.origin_y_m - 50.0],
        [np.nan, 40.0],
        [0.0, np.inf],
        [-np.inf, np.nan],
        [1e300, -1e300],
    ])
    with OrbitTable.load(table_path) as t:
        for n in (len(q), 40):  # the scalar path and the vectorised path
            qq = np.resize(q, (n, 2))
            r = t.lookup(qq)
            assert not r.valid.any()
            assert np.isnan(r.centre_xy_m).all() and np.isnan(r.height_m).all()
            assert np.isnan(r.std_m).all()


def test_scalar_and_vector_paths_identical(table_path):
    rng = np.random.default_rng(11)
    xy = rng.uniform([-30, 20], [70, 95], (500, 2))
    with OrbitTable.load(table_path) as t:
        for n in (1, 6, 12):
            a, b = t._lookup_scalar(xy[:n]), t._lookup_vec(xy[:n])
            for u, v in zip((a.centre_xy_m, a.height_m, a.std_m), (b.centre_xy_m, b.height_m, b.std_m)):
                assert np.array_equal(u, v, equal_nan=True)
            assert np.array_equal(a.valid, b.valid)
        big = t.lookup(xy)
        small = [t.lookup(xy[k : k + 5]) for k in range(0, 500, 5)]
        assert np.array_equal(big.valid, np.concatenate([s.valid for s in small]))
        assert np.array_equal(big.height_m, np.concatenate([s.height_m for s in small]), equal_nan=True)
        assert 0 < big.valid.sum() < 500


def _edge_queries(grid: GridSpec, valid, rng) -> tuple[np.ndarray, list[bool]]:
    """Grid edges (exactly and just beyond half a step), masked and valid nodes, NaN/inf,
    then random positions around the grid; with the expected validity of the first rows."""
    st, ox, oy = grid.step_m, grid.origin_x_m, grid.origin_y_m
    xm, ym = ox + (grid.nx - 1) * st, oy + (grid.ny - 1) * st
    i = next(r for r in range(grid.ny) if valid[r, 0] and valid[r, -1])  # both ends valid
    j = next(c for c in range(grid.nx) if valid[0, c] and valid[-1, c])
    y, x = oy + i * st, ox + j * st
    mi, mj = np.argwhere(~valid)[0]
    vi, vj = np.argwhere(valid)[0]
    eps = 1e-9
    rows = [
        ([ox - 0.5 * st, y], True), ([ox - 0.5 * st - eps, y], False),
        ([xm + 0.5 * st - eps, y], True), ([xm + 0.5 * st + eps, y], False),
        ([xm + 0.75 * st, y], False), ([x, oy - 0.5 * st + eps], True),
        ([x, oy - 0.5 * st - eps], False), ([x, ym + 0.5 * st - eps], True),
        ([x, ym + 0.99 * st], False), ([ox - 3 * st, y], False),
        ([xm + 40 * st, ym + 40 * st], False), ([ox + mj * st, oy + mi * st], False),
        ([ox + vj * st + 0.49 * st, oy + vi * st - 0.49 * st], True),
        ([np.nan, y], False), ([x, np.inf], False), ([-np.inf, np.nan], False),
        ([1e308, -1e308], False),
    ]
    lo, hi = np.array([ox, oy]) - 2 * st, np.array([xm, ym]) + 2 * st
    q = np.concatenate([np.array([p for p, _ in rows]), rng.uniform(lo, hi, (200, 2))])
    return q, [ok for _, ok in rows]


def test_small_n_path_equals_vectorised_path_everywhere(table_path, grid):
    valid = _fields(grid)[3]
    rng = np.random.default_rng(5)
    q, want = _edge_queries(grid, valid, rng)
    with OrbitTable.load(table_path) as t:
        # every position alone, and random mixes of every size the small-N path takes
        batches = [q[i : i + 1] for i in range(len(q))]
        batches += [q[rng.choice(len(q), n)] for n in range(13) for _ in range(20)]
        for xy in batches:
            a, b = t._lookup_scalar(xy), t._lookup_vec(xy)
            assert type(a) is type(b)
            for u, v in zip((a.centre_xy_m, a.height_m, a.std_m, a.valid),
                            (b.centre_xy_m, b.height_m, b.std_m, b.valid)):
                assert u.shape == v.shape and u.dtype == v.dtype
                assert np.array_equal(u, v, equal_nan=True)
                assert u.flags.writeable  # callers may patch stages in place
            assert np.isfinite(a.height_m[a.valid]).all()
            assert np.isnan(a.height_m[~a.valid]).all()
        # half a step out is still the edge node; anything beyond is invalid (both paths)
        assert t.lookup(q[: len(want)]).valid.tolist() == want
        assert t._lookup_vec(q[: len(want)]).valid.tolist() == want


def test_fast_lookup_constructor_matches_the_dataclass():
    from companion.datatypes import OrbitLookup
    from companion.orbit_table import _lookup_maker

    make = _lookup_maker()
    c, h, s, v = np.zeros((2, 2)), np.ones(2), np.full(2, 0.5), np.array([True, False])
    got, want = make(c, h, s, v), OrbitLookup(c, h, s, v)
    assert type(got) is OrbitLookup
    assert all(getattr(got, f) is getattr(want, f) for f in OrbitLookup.__slots__)
    with pytest.raises(AttributeError):  # still frozen
        got.height_m = h  # type: ignore[misc]


def test_lookup_input_types_agree(table_path):
    """float64 arrays go straight in; lists, ints, float32, big-endian and non-contiguous
    inputs are converted first and give the same orbits."""
    xy = np.array([[-20.0, 35.5], [0.0, 40.0], [12.0, 60.0], [51.0, 70.0]])
    with OrbitTable.load(table_path) as t:
        want = t.lookup(xy)
        wide = np.zeros((4, 4))
        wide[:, ::2] = xy
        for other in (xy.tolist(), xy.astype(">f8"), xy.astype(np.float32), xy.astype(int),
                      wide[:, ::2]):
            got = t.lookup(other)  # type: ignore[arg-type]
            ref = t.lookup(np.asarray(other, dtype=np.float64))
            assert np.array_equal(got.valid, ref.valid)
            assert np.array_equal(got.height_m, ref.height_m, equal_nan=True)
            assert np.array_equal(got.centre_xy_m, ref.centre_xy_m, equal_nan=True)
        assert np.array_equal(t.lookup(xy.astype(">f8")).height_m, want.height_m, equal_nan=True)
        assert np.array_equal(t.lookup(wide[:, ::2]).height_m, want.height_m, equal_nan=True)


def test_lookup_shapes(table_path):
    with OrbitTable.load(table_path) as t:
        assert t.lookup(np.array([0.0, 40.0])).valid.shape == (1,)
        assert t.lookup(np.zeros((0, 2))).valid.shape == (0,)
        with pytest.raises(ValueError, match=r"\(N, 2\)"):
            t.lookup(np.zeros((3, 3)))


def test_lookup_after_close_is_invalid(table_path):
    t = OrbitTable.load(table_path)
    t.close()
    r = t.lookup(np.array([[0.0, 40.0]] * 6))
    assert not r.valid.any() and np.isnan(r.height_m).all()


def test_params_hash_sections(params):
    import dataclasses

    # with the exact band on, the hash of the three sections; off, the same without the
    # band's keys (tables built before those keys existed keep their hash)
    on = dataclasses.replace(params, tables=dataclasses.replace(params.tables, exact_band_m=3.0))
    assert table_params_hash(on) == on.hash("feasible", "orbit", "tables")
    off = dataclasses.replace(params, tables=dataclasses.replace(params.tables, exact_band_m=0.0,
                                                                 exact_jump_m=0.0))
    d = off.section_dict("feasible", "orbit", "tables")
    for k in ("exact_band_m", "exact_step_m", "exact_jump_m"):
        d["tables"].pop(k)
    assert table_params_hash(off) == hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()


# ------------------------------------------------------------------------- refusals
def _resign(raw: bytes, edit) -> bytes:
    """Re-write a table's header with ``edit(header)`` and a fresh header checksum, keeping
    the data: to reach the checks behind the header checksum."""
    magic, version, hlen = struct.unpack_from("<8sII", raw)
    header = json.loads(raw[16 : 16 + hlen])
    edit(header)
    data_start = 16 + hlen + 32
    data_start += -data_start % 4096
    blob = json.dumps(header, sort_keys=True).encode()
    head = struct.pack("<8sII", magic, version, len(blob)) + blob
    head += hashlib.sha256(head).digest()
    if len(head) > data_start:
        pytest.fail("test header grew past the data offset")
    head += b"\0" * (-len(head) % 4096)
    return head + raw[data_start:]


def _refused(tmp_path, raw: bytes, match: str, **kw):
    p = tmp_path / "bad.tbl"
    p.write_bytes(raw)
    with pytest.raises(TableError, match=match):
        OrbitTable.load(p, **kw)


def test_refuses_missing_and_empty(tmp_path):
    with pytest.raises(TableError, match="cannot open"):
        OrbitTable.load(tmp_path / "nope.tbl")
    _refused(tmp_path, b"", "truncated")


def test_refuses_bad_magic(tmp_path, table_path):
    raw = table_path.read_bytes()
    _refused(tmp_path, b"GARBAGE!" + raw[8:], "not an orbit table")


def test_refuses_wrong_version(tmp_path, table_path):
    raw = table_path.read_bytes()
    bad = raw[:8] + struct.pack("<I", FORMAT_VERSION + 1) + raw[12:]
    _refused(tmp_path, bad, f"format version {FORMAT_VERSION + 1}, this loader reads version {FORMAT_VERSION}")


def test_refuses_damaged_header(tmp_path, table_path):
    raw = bytearray(table_path.read_bytes())
    i = raw.index(b'"map_hash"') + 13
    raw[i] ^= 0x01
    _refused(tmp_path, bytes(raw), "header checksum mismatch")


def test_refuses_implausible_header_length(tmp_path, table_path):
    raw = table_path.read_bytes()
    _refused(tmp_path, raw[:12] + struct.pack("<I", 2**31) + raw[16:], "implausible")


def test_refuses_damaged_records_naming_the_tile(tmp_path, table_path):
    raw = bytearray(table_path.read_bytes())
    hlen = struct.unpack_from("<I", raw, 12)[0]
    start = 16 + hlen + 32
    start += -start % 4096
    per_tile = 8 * 8 * 16
    raw[start + 7 * per_tile + 100] ^= 0xFF  # tile index 7 = row 1, col 2 (5 tiles a row)
    _refused(tmp_path, bytes(raw), r"records of tile \(row 1, col 2\) are damaged")


def test_refuses_damaged_mask(tmp_path, table_path):
    raw = bytearray(table_path.read_bytes())
    raw[-2] ^= 0x01  # last real mask byte before the sentinel
    _refused(tmp_path, bytes(raw), "valid mask of tile")


def test_refuses_truncated_and_trailing(tmp_path, table_path):
    raw = table_path.read_bytes()
    _refused(tmp_path, raw[:-100], r"truncated: \d+ bytes, the table needs")
    _refused(tmp_path, raw[:20], "truncated")
    _refused(tmp_path, raw + b"\0" * 7, "7 unexpected trailing bytes")


def test_refuses_wrong_map_and_params(tmp_path, table_path):
    with pytest.raises(TableError, match="built for another map"):
        OrbitTable.load(table_path, expected_map_hash="c" * 64)
    with pytest.raises(TableError, match="built with other parameters"):
        OrbitTable.load(table_path, MAP, expected_params_hash="d" * 64)


def test_verify_data_off_still_checks_header(tmp_path, table_path):
    raw = bytearray(table_path.read_bytes())
    raw[-2] ^= 0x01
    p = tmp_path / "damaged_data.tbl"
    p.write_bytes(bytes(raw))
    OrbitTable.load(p, verify_data=False).close()  # data not hashed: caller's choice
    with pytest.raises(TableError):
        OrbitTable.load(p)


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda h: h.pop("map_hash"), "no 'map_hash'"),
        (lambda h: h["grid"].update(nx=0), "nx must be >= 1"),
        (lambda h: h["grid"].update(step_m=-1.0), "step_m must be > 0"),
        (lambda h: h["grid"].update(nx="37"), "wrong type"),
        (lambda h: h["storage"].update(n_tiles_x=2), "tile counts disagree"),
        (lambda h: h["storage"].update(n_records=5), "n_records disagrees"),
        (lambda h: h["storage"].update(records_dtype="<f8"), "unsupported storage dtypes"),
        (lambda h: h.update(fields=["a", "b", "c", "d"]), "unexpected record fields"),
        (lambda h: h.update(tile_crc32=[]), "tile checksums"),
        (lambda h: h.update(height_inflate_std=-1), "height_inflate_std"),
        (lambda h: h.update(version=2), "disagrees with the prelude"),
        (lambda h: h.update(data_sha256="0" * 64), "data checksum mismatch"),
    ],
)
def test_refuses_bad_header_fields(tmp_path, table_path, edit, match):
    _refused(tmp_path, _resign(table_path.read_bytes(), edit), match)


def test_refuses_mask_value_disagreement(tmp_path, grid):
    # A table whose data checksum is right but whose records contradict the mask.
    off, h, s, valid = _fields(grid)
    p = write_table(tmp_path / "t.tbl", grid=grid, centre_offset_m=off, height_m=h,
                    height_std_m=s, valid=valid, map_hash=MAP, params_hash=PAR,
                    height_inflate_std=1.0, tile_cells=8)
    raw = bytearray(p.read_bytes())
    hlen = struct.unpack_from("<I", raw, 12)[0]
    start = 16 + hlen + 32
    start += -start % 4096
    n_rec = 3 * 5 * 64 + 1
    mask_at = start + n_rec * 16
    k = next(i for i in range(n_rec - 1) if raw[mask_at + i] == 0)
    raw[mask_at + k] = 1  # mark a NaN record valid
    data = bytes(raw[start:])

    def fix(hd):
        hd["data_sha256"] = hashlib.sha256(data).hexdigest()

    _refused(tmp_path, _resign(bytes(raw), fix), "records disagree with the valid mask")


def test_writer_refuses_bad_input(tmp_path, grid):
    off, h, s, valid = _fields(grid)
    kw = dict(grid=grid, centre_offset_m=off, height_m=h, height_std_m=s, valid=valid,
              map_hash=MAP, params_hash=PAR, height_inflate_std=1.0)
    with pytest.raises(TableError, match="height_m has shape"):
        write_table(tmp_path / "x", **{**kw, "height_m": h[:-1]})
    bad = h.copy()
    bad[valid] = np.nan
    with pytest.raises(TableError, match="non-finite"):
        write_table(tmp_path / "x", **{**kw, "height_m": bad})
    with pytest.raises(TableError, match="height_std_m must be >= 0"):
        write_table(tmp_path / "x", **{**kw, "height_std_m": -s})
    with pytest.raises(TableError, match="height_inflate_std"):
        write_table(tmp_path / "x", **{**kw, "height_inflate_std": -1.0})
    with pytest.raises(TableError, match="tile_cells"):
        write_table(tmp_path / "x", **kw, tile_cells=0)
    assert not list(tmp_path.iterdir())  # nothing half-written left behind


def test_magic_constant():
    assert MAGIC == b"CRORBTBL" and len(MAGIC) == 8
