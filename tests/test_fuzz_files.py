"""Fuzzing the files the board reads: parameter files (companion/params.py) and orbit tables
(companion/orbit_table.py). A bad file gives ParamsError / TableError saying what is
wrong, never another exception; a file that loads gives sane values."""

from __future__ import annotations

import hashlib
import json
import math
import random
import struct
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from companion.orbit_table import OrbitTable, TableError
from companion.params import ParamsError, default_params_path, load_params, params_from_mapping
from tests._companion_peer import make_table

SETTINGS = settings(deadline=None, suppress_health_check=list(HealthCheck), max_examples=400)
DEFAULT = tomllib.loads(default_params_path().read_text())
KEYS = [(s, k) for s, tab in DEFAULT.items() for k in tab]

value = st.one_of(
    st.none(), st.booleans(), st.integers(-2**70, 2**70), st.text(max_size=10),
    st.floats(allow_nan=True, allow_infinity=True), st.lists(st.integers(), max_size=3),
    st.dictionaries(st.text(max_size=4), st.integers(), max_size=2),
    st.sampled_from([0, -1, 0.0, -0.0, 1e-300, 1e300, 80, 79.9, math.pi, 2**63]),
)


def _assert_params_sane(p: Any) -> None:
    e = p.envelope
    assert 0 < e.airspeed_min_m_s < e.airspeed_max_m_s and math.isfinite(e.airspeed_max_m_s)
    assert 0 < e.bank_max_deg < 80 and e.climb_max_m_s > 0 and e.sink_max_m_s > 0
    assert p.companion.tick_s > 0 and 1 <= p.nmpc.horizon <= 200
    for sec in p.section_dict().values():
        for v in sec.values():
            assert not isinstance(v, float) or math.isfinite(v)


@SETTINGS
@given(muts=st.lists(st.tuples(st.sampled_from(KEYS), value, st.sampled_from(
    ["set", "drop", "extra", "section"])), min_size=1, max_size=4))
def test_mutated_params_mapping_loads_sane_or_names_the_problem(muts):
    data = {s: dict(t) for s, t in DEFAULT.items()}
    for (sec, key), v, op in muts:
        if not isinstance(data[sec], dict):
            continue  # this section was already replaced by garbage
        if op == "set":
            data[sec][key] = v
        elif op == "drop":
            data[sec].pop(key, None)
        elif op == "extra":
            data[sec][key + "_x"] = v
        else:
            data[sec] = v
    try:
        _assert_params_sane(params_from_mapping(data, source="fuzz.toml"))
    except ParamsError as exc:
        assert str(exc).startswith("fuzz.toml")


def test_seeded_byte_mutations_of_the_params_file(tmp_path: Path):
    """2 000 byte-mutated copies of params/default.toml: ParamsError or sane params."""
    rng = random.Random(5)
    raw = default_params_path().read_bytes()
    path = tmp_path / "p.toml"
    errors = ok = 0
    for _ in range(2_000):
        b = bytearray(raw)
        for _ in range(rng.randint(1, 3)):
            i = rng.randrange(len(b))
            r = rng.random()
            if r < 0.4:
                b[i] = rng.choice(b"0123456789.-+eE=[]\"'#\n nanif\xff\x00")
            elif r < 0.7:
                del b[i:i + rng.randint(1, 5)]
            else:
                b[i:i] = rng.choice([b"1e400", b"nan", b"inf", b"-", b"\n[x]\n", b"\xc3"])
        path.write_bytes(bytes(b))
        try:
            _assert_params_sane(load_params(path))
            ok += 1
        except ParamsError as exc:
            assert str(path) in str(exc)
            errors += 1
    assert errors > 400 and ok > 5


# --- orbit tables ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def table_bytes(tmp_path_factory) -> bytes:
    path = tmp_path_factory.mktemp("t") / "t.crtbl"
    make_table(path, size_m=400.0, step_m=20.0, masked_x_above=100.0)
    return path.read_bytes()


def _split(raw: bytes) -> tuple[bytes, dict[str, Any], bytes]:
    _, _, hlen = struct.unpack_from("<8sII", raw)
    header = json.loads(raw[16:16 + hlen])
    head_end = 16 + hlen + 32
    return raw[:16], header, raw[head_end + (-head_end % 4096):]


def _join(header: dict[str, Any], data: bytes) -> bytes:
    """A header rewritten WITH a correct header checksum (a self-consistent lie)."""
    blob = json.dumps(header).encode()
    prelude = struct.pack("<8sII", b"CRORBTBL", 1, len(blob))
    head = prelude + blob + hashlib.sha256(prelude + blob).digest()
    pad = -len(head) % 4096
    return head + b"\x00" * pad + data


def _assert_lookups_sane(tbl: OrbitTable) -> None:
    rng = np.random.default_rng(0)
    xy = np.vstack([rng.uniform(-2e3, 2e3, (40, 2)), [[np.nan, 0.0], [np.inf, -np.inf],
                                                      [1e300, 1e300], [0.0, 0.0]]])
    for pts in (xy, xy[:3]):  # vector and scalar paths
        lk = tbl.lookup(pts)
        v = np.asarray(lk.valid, dtype=bool)
        assert np.isfinite(lk.centre_xy_m[v]).all() and np.isfinite(lk.height_m[v]).all()
        assert (lk.std_m[v] >= 0).all()


HEADER_PATHS = [("height_inflate_std",), ("grid", "origin_x_m"), ("grid", "step_m"),
                ("grid", "nx"), ("grid", "ny"), ("storage", "tile_cells"),
                ("storage", "n_tiles_x"), ("storage", "n_records"), ("tile_crc32",),
                ("data_sha256",), ("fields",), ("map_hash",), ("version",), ("grid",),
                ("storage", "records_dtype")]


@SETTINGS
@given(path=st.sampled_from(HEADER_PATHS), v=value)
def test_self_consistent_header_lies_are_refused_or_load_sane(table_bytes, tmp_path_factory,
                                                             path, v):
    _, header, rest = _split(table_bytes)
    node = header
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = v
    f = tmp_path_factory.getbasetemp() / "lie.crtbl"
    f.write_bytes(_join(header, rest))
    try:
        with OrbitTable.load(f) as tbl:
            _assert_lookups_sane(tbl)
    except TableError as exc:
        assert str(f) in str(exc)


def test_seeded_byte_mutations_of_a_table(table_bytes, tmp_path):
    """1 500 tables with flipped bytes, cut or extended: TableError naming the file, or
    (a flip in the zero padding) a table whose lookups are sane."""
    rng = random.Random(9)
    f = tmp_path / "m.crtbl"
    refused = 0
    for n in range(1_500):
        b = bytearray(table_bytes)
        r = n % 3
        if r == 0:
            for _ in range(rng.randint(1, 3)):
                b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
        elif r == 1:
            b = b[:rng.randrange(len(b))]
        else:
            b += bytes(rng.randint(1, 64))
        f.write_bytes(bytes(b))
        try:
            with OrbitTable.load(f) as tbl:
                _assert_lookups_sane(tbl)
        except TableError as exc:
            assert str(f) in str(exc)
            refused += 1
    assert refused > 1_200


def test_tile_crcs_of_the_wrong_shape_with_a_damaged_data_region(table_bytes, tmp_path):
    """Found while writing the header fuzzer: a header whose tile_crc32 entries are not pairs, with a
    data checksum mismatch, must still be a TableError."""
    _, header, rest = _split(table_bytes)
    header["tile_crc32"] = [7] * len(header["tile_crc32"])
    header["data_sha256"] = "0" * 64
    f = tmp_path / "crc.crtbl"
    f.write_bytes(_join(header, rest))
    with pytest.raises(TableError, match=r"tile_crc32 entries"):
        OrbitTable.load(f)
