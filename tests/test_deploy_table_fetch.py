"""Table delivery over real Zenoh sessions on 127.0.0.1: the GCS serves, the board fetches,
verifies and atomically replaces; every failure keeps the old table and leaves no part file."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from companion.orbit_table import OrbitTable, table_params_hash
from companion.table_fetch import (
    Manifest,
    TableFetchError,
    decode_manifest,
    fetch_table,
    get_manifest,
    key_table,
)
from companion.zenoh_session import ZenohOptions, open_session
from gcs_bridge.table_server import Snapshot, TableServeError, serve_table
from tests.conftest import ROOT
from tests.deploy_support import MAP_HASH, free_port, make_table

CHUNK = 16 * 1024  # small chunks: a 0.25 MB table goes in ~16 pieces


@pytest.fixture(scope="module")
def peers() -> Iterator[tuple[object, object]]:
    ep = f"tcp/127.0.0.1:{free_port()}"
    with open_session(ZenohOptions(mode="peer", listen=(ep,))) as gcs, open_session(
        ZenohOptions(mode="peer", connect=(ep,))
    ) as board:
        yield gcs, board


def parts(folder: Path) -> list[Path]:
    return sorted(folder.glob(".*part*"))


def test_fetch_verify_replace_then_up_to_date(peers, params, tmp_path):
    gcs, board = peers
    src = make_table(tmp_path / "gcs.table", params)
    dest = tmp_path / "board" / "orbit.table"
    dest.parent.mkdir()
    dest.write_bytes(b"old table")
    seen: list[int] = []
    with serve_table(gcs, "m1", src, chunk_bytes=CHUNK) as srv:
        res = fetch_table(board, "m1", dest, expected_map_hash=MAP_HASH,
                          expected_params_hash=table_params_hash(params),
                          progress=lambda d, t: seen.append(d))
        assert res.replaced and res.bytes_fetched == src.stat().st_size
        assert dest.read_bytes() == src.read_bytes()
        assert srv.manifest.n_chunks > 4 and len(seen) == srv.manifest.n_chunks
        with OrbitTable.load(dest, MAP_HASH, table_params_hash(params)) as t:
            assert t.map_hash == MAP_HASH
        again = fetch_table(board, "m1", dest)
        assert not again.replaced and again.bytes_fetched == 0
    assert parts(dest.parent) == []


def test_wrong_map_or_params_hash_is_refused_before_download(peers, params, tmp_path):
    gcs, board = peers
    src = make_table(tmp_path / "gcs.table", params, map_hash="b" * 64)
    dest = tmp_path / "orbit.table"
    dest.write_bytes(b"old")
    with serve_table(gcs, "m2", src, chunk_bytes=CHUNK) as srv:
        with pytest.raises(TableFetchError, match="another map"):
            fetch_table(board, "m2", dest, expected_map_hash=MAP_HASH)
        with pytest.raises(TableFetchError, match="other parameters"):
            fetch_table(board, "m2", dest, expected_params_hash="c" * 64)
        assert srv.queries == 2  # manifests only: no chunk was asked for
    assert dest.read_bytes() == b"old" and parts(tmp_path) == []


def _tamper(srv, data: bytes, sha_of: bytes) -> None:
    m = dataclasses.replace(srv.manifest, sha256=hashlib.sha256(sha_of).hexdigest(),
                            size_bytes=len(data))
    srv._snap = Snapshot(m, lambda off, n: data[off:off + n], srv._snap.stat)


def test_corruption_in_transit_fails_the_checksum(peers, params, tmp_path):
    gcs, board = peers
    src = make_table(tmp_path / "gcs.table", params)
    good = src.read_bytes()
    flipped = bytearray(good)
    flipped[len(good) // 2] ^= 0xFF
    dest = tmp_path / "orbit.table"
    dest.write_bytes(b"old")
    with serve_table(gcs, "m3", src, chunk_bytes=CHUNK) as srv:
        _tamper(srv, bytes(flipped), sha_of=good)  # announces the good hash, sends bad bytes
        with pytest.raises(TableFetchError, match="checksum mismatch"):
            fetch_table(board, "m3", dest)
    assert dest.read_bytes() == b"old" and parts(tmp_path) == []


def test_table_that_matches_its_hash_but_is_damaged_is_never_installed(peers, params, tmp_path):
    gcs, board = peers
    src = make_table(tmp_path / "gcs.table", params)
    bad = bytearray(src.read_bytes())
    bad[-100] ^= 0xFF  # inside the data region: the table's own data checksum catches it
    dest = tmp_path / "orbit.table"
    dest.write_bytes(b"old")
    with serve_table(gcs, "m4", src, chunk_bytes=CHUNK) as srv:
        _tamper(srv, bytes(bad), sha_of=bytes(bad))
        with pytest.raises(TableFetchError, match="failed verification"):
            fetch_table(board, "m4", dest)
    assert dest.read_bytes() == b"old" and parts(tmp_path) == []


def test_interrupted_fetch_leaves_old_table_and_no_half_file(peers, params, tmp_path):
    gcs, board = peers
    src = make_table(tmp_path / "gcs.table", params)
    dest = tmp_path / "orbit.table"
    dest.write_bytes(b"old")

    def die(done: int, total: int) -> None:
        if done > total // 2:
            raise KeyboardInterrupt  # power cut / Ctrl-C half way

    with serve_table(gcs, "m5", src, chunk_bytes=CHUNK), pytest.raises(KeyboardInterrupt):
        fetch_table(board, "m5", dest, progress=die)
    assert dest.read_bytes() == b"old" and parts(tmp_path) == []


def test_table_changing_on_the_gcs_mid_fetch_never_mixes_versions(peers, params, tmp_path):
    gcs, board = peers
    src = make_table(tmp_path / "gcs.table", params)
    old = src.read_bytes()
    dest = tmp_path / "orbit.table"
    state = {"rebuilt": False, "announce": False}

    def rebuild(done: int, total: int) -> None:
        if not state["rebuilt"]:
            time.sleep(0.01)  # a distinct mtime
            make_table(src, params, height_m=80.0)
            state["rebuilt"] = True
            if state["announce"]:  # another UAV starts a fetch: the server re-reads the file
                assert get_manifest(board, "m6").sha256 == hashlib.sha256(src.read_bytes()).hexdigest()

    with serve_table(gcs, "m6", src, chunk_bytes=CHUNK):
        # Nobody asked for the new manifest: this fetch completes with the old version, whole.
        res = fetch_table(board, "m6", dest, progress=rebuild)
        assert res.replaced and dest.read_bytes() == old != src.read_bytes()
        dest.unlink()
        state.update(rebuilt=False, announce=True)
        make_table(src, params)
        with pytest.raises(TableFetchError, match="table changed"):
            fetch_table(board, "m6", dest, progress=rebuild)
        assert not dest.exists() and parts(tmp_path) == []
        res = fetch_table(board, "m6", dest)  # a fresh fetch gets the new version whole
    assert res.replaced and dest.read_bytes() == src.read_bytes()


def test_no_server_times_out_with_a_clear_message(peers, tmp_path):
    _, board = peers
    with pytest.raises(TableFetchError, match=r"no answer .* table-serve"):
        fetch_table(board, "nobody", tmp_path / "t.table", timeout_s=0.5)
    with pytest.raises(TableFetchError, match="does not exist"):
        fetch_table(board, "nobody", tmp_path / "no" / "t.table", timeout_s=0.5)


def test_server_refuses_a_bad_table_and_bad_chunk_queries(peers, params, tmp_path):
    gcs, board = peers
    junk = tmp_path / "junk.table"
    junk.write_bytes(b"not a table at all")
    with pytest.raises(TableServeError, match="refusing to serve a bad table"):
        serve_table(gcs, "m7", junk)
    with pytest.raises(TableServeError, match="cannot read"):
        serve_table(gcs, "m7", tmp_path / "missing.table")
    src = make_table(tmp_path / "gcs.table", params)
    with serve_table(gcs, "m7", src, chunk_bytes=CHUNK) as srv:
        sha = srv.manifest.sha256
        assert get_manifest(board, "m7").sha256 == sha  # (waits for the queryable to be known)
        for sel, msg in ((f"chunk=9999;sha256={sha}", "no chunk"), (f"chunk=x;sha256={sha}", "no chunk"),
                         ("chunk=0;sha256=00", "table changed")):
            replies = list(board.get(f"{key_table('m7')}?{sel}", timeout=2.0))
            assert replies and replies[0].err is not None, sel
            assert msg in replies[0].err.payload.to_string()


GOOD = json.loads(Manifest("orbit", 5000, "0" * 64, 1024, "m", "p").encode())


@pytest.mark.parametrize(
    ("change", "msg"),
    [
        ({"schema": "x"}, "not a table manifest"),
        ({"version": 2}, "version"),
        ({"size_bytes": 0}, "out of range"),
        ({"size_bytes": "5000"}, "not int"),
        ({"chunk_bytes": 10}, "chunk size"),
        ({"sha256": "zz"}, "hex SHA-256"),
        ({"n_chunks": 2}, "n_chunks"),
    ],
)
def test_bad_manifests_are_rejected(change, msg):
    with pytest.raises(TableFetchError, match=msg):
        decode_manifest(json.dumps({**GOOD, **change}).encode())
    with pytest.raises(TableFetchError, match="not JSON"):
        decode_manifest(b"\xff{")


def test_cli_serve_and_fetch(params, tmp_path, capsys):
    """`relay-gcs table-serve` in its own process, `relay-companion table-fetch` here."""
    from companion.cli import main

    src = make_table(tmp_path / "gcs.table", params)
    port = free_port()
    srv = subprocess.Popen(
        [sys.executable, "-m", "gcs_bridge.cli", "table-serve", "--table", str(src),
         "--mission", "cli", "--listen", f"tcp/127.0.0.1:{port}", "--for-s", "60"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        line = srv.stdout.readline()  # type: ignore[union-attr]
        assert "serving" in line, srv.stderr.read()  # type: ignore[union-attr]
        dest = tmp_path / "orbit.table"
        rc = main(["table-fetch", "--out", str(dest), "--mission", "cli", "--map-hash", MAP_HASH,
                   "--connect", f"tcp/127.0.0.1:{port}", "--timeout-s", "5"])
        out = capsys.readouterr()
        assert rc == 0, out.err
        assert "replaced" in out.out and dest.read_bytes() == src.read_bytes()
        rc = main(["table-fetch", "--out", str(dest), "--mission", "cli", "--map-hash", "f" * 64,
                   "--connect", f"tcp/127.0.0.1:{port}", "--timeout-s", "5"])
        assert rc == 1 and "another map" in capsys.readouterr().err
    finally:
        srv.terminate()
        srv.wait(10)
