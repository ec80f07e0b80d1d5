"""Fetch an orbit table from the GCS over a Zenoh queryable, safely.

The GCS serves a table (``relay-gcs table-serve``, :mod:`gcs_bridge.table_server`) on
``convoy-relay/<mission>/tables/<name>``:

* a query with no parameters returns a JSON *manifest* (size, SHA-256, chunk size, the
  table's map and params hashes);
* ``?chunk=<i>;sha256=<hex>`` returns chunk ``i`` of exactly that file version (a server
  whose file changed since the manifest answers with an error, so versions never mix).

:func:`fetch_table` checks the manifest's hashes against what the board expects *before*
downloading, writes the chunks to a temporary file beside the destination, checks size and
SHA-256, fsyncs, opens it with :meth:`OrbitTable.load` (header checksum, format version, data
checksum, expected hashes) and only then atomically replaces the old table
(``os.replace``) and fsyncs the folder. On any failure the temporary file is removed and the
old table is untouched: a half-written table is never used. A running service keeps the
table it opened (the old inode) until it restarts.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from companion.messages import PREFIX
from companion.orbit_table import OrbitTable, TableError

MANIFEST_SCHEMA = "convoy-relay/table-manifest"
MANIFEST_VERSION = 1
CHUNK_BYTES = 512 * 1024
MAX_TABLE_BYTES = 8 * 1024**3
CHUNK_TRIES = 3


class TableFetchError(RuntimeError):
    """The table could not be fetched or failed verification; the old one is untouched."""


def _chunk_name(name: str, what: str) -> str:
    if not name or any(not (c.isalnum() or c in "-_") for c in name):
        raise ValueError(f"{what} {name!r} must be non-empty letters, digits, '-' or '_'")
    return name


def key_table(mission: str, name: str = "orbit") -> str:
    """The key expression a table is served on."""
    return f"{PREFIX}/{_chunk_name(mission, 'mission')}/tables/{_chunk_name(name, 'table name')}"


@dataclass(frozen=True, slots=True)
class Manifest:
    name: str
    size_bytes: int
    sha256: str
    chunk_bytes: int
    map_hash: str
    params_hash: str

    @property
    def n_chunks(self) -> int:
        return max(1, -(-self.size_bytes // self.chunk_bytes))

    def encode(self) -> bytes:
        d = {"schema": MANIFEST_SCHEMA, "version": MANIFEST_VERSION, "name": self.name,
             "size_bytes": self.size_bytes, "sha256": self.sha256,
             "chunk_bytes": self.chunk_bytes, "n_chunks": self.n_chunks,
             "map_hash": self.map_hash, "params_hash": self.params_hash}
        return json.dumps(d).encode()


def decode_manifest(raw: bytes) -> Manifest:
    """Validate a manifest payload; raises :class:`TableFetchError` saying what is wrong."""
    try:
        d = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise TableFetchError(f"table manifest is not JSON ({exc})") from exc
    if not isinstance(d, dict) or d.get("schema") != MANIFEST_SCHEMA:
        raise TableFetchError(f"not a table manifest (schema {d.get('schema') if isinstance(d, dict) else d!r})")
    if d.get("version") != MANIFEST_VERSION:
        raise TableFetchError(f"table manifest version {d.get('version')!r}, expected {MANIFEST_VERSION}")

    def need(key: str, typ: type) -> Any:
        v = d.get(key)
        if not isinstance(v, typ) or isinstance(v, bool):
            raise TableFetchError(f"table manifest field {key!r} missing or not {typ.__name__}: {v!r}")
        return v

    m = Manifest(need("name", str), need("size_bytes", int), need("sha256", str),
                 need("chunk_bytes", int), need("map_hash", str), need("params_hash", str))
    if not 0 < m.size_bytes <= MAX_TABLE_BYTES:
        raise TableFetchError(f"table manifest size {m.size_bytes} bytes is out of range")
    if not 1024 <= m.chunk_bytes <= 64 * 1024 * 1024:
        raise TableFetchError(f"table manifest chunk size {m.chunk_bytes} is out of range")
    if len(m.sha256) != 64 or any(c not in "0123456789abcdef" for c in m.sha256):
        raise TableFetchError(f"table manifest sha256 {m.sha256!r} is not a hex SHA-256")
    if d.get("n_chunks") != m.n_chunks:
        raise TableFetchError(f"table manifest n_chunks {d.get('n_chunks')!r} != {m.n_chunks}")
    return m


@dataclass(frozen=True, slots=True)
class FetchResult:
    path: Path
    manifest: Manifest
    replaced: bool  # False: the file on disk already had this SHA-256
    bytes_fetched: int


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1024 * 1024), b""):
            h.update(block)
    return h.hexdigest()


def _get_one(session: Any, selector: str, timeout_s: float) -> bytes:
    """The first OK reply's payload; TableFetchError with the server's error or a timeout."""
    errors: list[str] = []
    for reply in session.get(selector, timeout=timeout_s):
        if reply.ok is not None:
            return bytes(reply.ok.payload.to_bytes())
        errors.append(reply.err.payload.to_string())
    if errors:
        raise TableFetchError(f"GCS refused {selector}: {errors[0]}")
    raise TableFetchError(f"no answer to {selector} within {timeout_s:g} s (is `relay-gcs table-serve` running and reachable?)")


def get_manifest(session: Any, mission: str, name: str = "orbit", timeout_s: float = 10.0) -> Manifest:
    """Ask for the manifest, retrying in short queries until ``timeout_s`` (a link or a
    queryable that is still coming up answers nothing at first)."""
    deadline = time.monotonic() + timeout_s
    key = key_table(mission, name)
    while True:
        left = deadline - time.monotonic()
        try:
            return decode_manifest(_get_one(session, key, max(0.05, min(1.0, left))))
        except TableFetchError as exc:
            if "no answer" not in str(exc) or left <= 1.0:
                if "no answer" in str(exc):
                    raise TableFetchError(
                        f"no answer to {key} within {timeout_s:g} s (is `relay-gcs table-serve` "
                        "running and reachable?)"
                    ) from exc
                raise


def _fsync_dir(path: Path) -> None:
    with contextlib.suppress(OSError):  # not every filesystem allows fsync on a folder
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def fetch_table(
    session: Any,
    mission: str,
    dest: str | Path,
    *,
    name: str = "orbit",
    expected_map_hash: str | None = None,
    expected_params_hash: str | None = None,
    timeout_s: float = 10.0,
    progress: Callable[[int, int], None] | None = None,
) -> FetchResult:
    """Fetch table ``name`` of ``mission`` into ``dest``; see the module docstring."""
    dest = Path(dest)
    if not dest.parent.is_dir():
        raise TableFetchError(f"destination folder {dest.parent} does not exist")
    m = get_manifest(session, mission, name, timeout_s)
    if expected_map_hash is not None and m.map_hash != expected_map_hash:
        raise TableFetchError(
            f"the GCS serves a table for another map (map hash {m.map_hash[:16]}..., expected "
            f"{expected_map_hash[:16]}...): not fetched"
        )
    if expected_params_hash is not None and m.params_hash != expected_params_hash:
        raise TableFetchError(
            f"the GCS serves a table built with other parameters (params hash "
            f"{m.params_hash[:16]}..., expected {expected_params_hash[:16]}...): not fetched"
        )
    if dest.is_file() and file_sha256(dest) == m.sha256:
        _verify(dest, expected_map_hash, expected_params_hash)
        return FetchResult(dest, m, replaced=False, bytes_fetched=0)
    tmp = dest.with_name(f".{dest.name}.part{os.getpid()}")
    try:
        got = _download(session, mission, name, m, tmp, timeout_s, progress)
        _verify(tmp, expected_map_hash, expected_params_hash)
        os.replace(tmp, dest)
        _fsync_dir(dest.parent)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    return FetchResult(dest, m, replaced=True, bytes_fetched=got)


def _download(
    session: Any, mission: str, name: str, m: Manifest, tmp: Path, timeout_s: float,
    progress: Callable[[int, int], None] | None,
) -> int:
    key = key_table(mission, name)
    h = hashlib.sha256()
    done = 0
    with open(tmp, "wb") as f:
        for i in range(m.n_chunks):
            want = min(m.chunk_bytes, m.size_bytes - i * m.chunk_bytes)
            data = b""
            for attempt in range(CHUNK_TRIES):
                try:
                    data = _get_one(session, f"{key}?chunk={i};sha256={m.sha256}", timeout_s)
                    break
                except TableFetchError as exc:
                    if "refused" in str(exc) or attempt == CHUNK_TRIES - 1:
                        raise TableFetchError(f"chunk {i + 1}/{m.n_chunks}: {exc}") from exc
            if len(data) != want:
                raise TableFetchError(
                    f"chunk {i + 1}/{m.n_chunks} has {len(data)} bytes, expected {want}"
                )
            f.write(data)
            h.update(data)
            done += len(data)
            if progress is not None:
                progress(done, m.size_bytes)
        f.flush()
        os.fsync(f.fileno())
    if h.hexdigest() != m.sha256:
        raise TableFetchError(
            f"checksum mismatch: got SHA-256 {h.hexdigest()[:16]}..., the GCS announced "
            f"{m.sha256[:16]}...; old table kept"
        )
    return done


def _verify(path: Path, map_hash: str | None, params_hash: str | None) -> None:
    try:
        # memory-mapped: a city-sized table is verified page by page, not read into RAM
        OrbitTable.load(path, map_hash, params_hash, verify_data=True, mmap_file=True).close()
    except TableError as exc:
        raise TableFetchError(f"fetched table failed verification: {exc}; old table kept") from exc
