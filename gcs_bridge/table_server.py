"""Serve an orbit table to the UAVs over a Zenoh queryable (the GCS side of
:mod:`companion.table_fetch`, whose module docstring describes the protocol).

The file is validated with :meth:`OrbitTable.load` before it is served and kept open as one
snapshot (manifest + the open file): chunks are read from that open file, so a table that is
rebuilt and atomically replaced on disk (``write_table`` renames) does not change under a
fetch, and a city-sized table is never read into memory whole. The file is re-opened when
its mtime or size changes; a chunk query naming an older SHA-256 then gets an error reply,
so a fetch never mixes two versions.
"""

from __future__ import annotations

import hashlib
import os
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from companion.orbit_table import OrbitTable, TableError
from companion.table_fetch import CHUNK_BYTES, Manifest, key_table


class TableServeError(RuntimeError):
    """The table cannot be served; the message says why."""


@dataclass(frozen=True, slots=True)
class Snapshot:
    manifest: Manifest
    read: Callable[[int, int], bytes]  # (offset, length) -> bytes of this version
    stat: tuple[int, int]  # (mtime_ns, size) it was opened at
    close: Callable[[], None] = lambda: None


def load_snapshot(path: Path, name: str, chunk_bytes: int = CHUNK_BYTES) -> Snapshot:
    try:
        f = open(path, "rb")  # noqa: SIM115 - kept open: chunks are read from this version
    except OSError as exc:
        raise TableServeError(f"cannot read table {path}: {exc.strerror or exc}") from exc
    try:
        st = os.fstat(f.fileno())
        h = hashlib.sha256()
        for block in iter(lambda: f.read(1024 * 1024), b""):
            h.update(block)
        try:
            table = OrbitTable.load(path, verify_data=True, mmap_file=True)
        except TableError as exc:
            raise TableServeError(f"refusing to serve a bad table: {exc}") from exc
        try:
            m = Manifest(name, st.st_size, h.hexdigest(), chunk_bytes, table.map_hash,
                         table.params_hash)
        finally:
            table.close()
    except BaseException:
        f.close()
        raise
    if os.stat(path).st_ino != st.st_ino:  # replaced while we hashed it: try again later
        f.close()
        raise TableServeError(f"{path} was replaced while being read")
    fd = f.fileno()
    return Snapshot(m, lambda off, n: os.pread(fd, n, off), (st.st_mtime_ns, st.st_size), f.close)


class TableServer:
    """Answers manifest and chunk queries for one table file. Use as a context manager."""

    def __init__(self, session: Any, mission: str, path: str | Path, name: str = "orbit",
                 chunk_bytes: int = CHUNK_BYTES) -> None:
        self.path = Path(path)
        self.name = name
        self.key = key_table(mission, name)
        self.chunk_bytes = chunk_bytes
        self._lock = threading.Lock()
        self._snap = load_snapshot(self.path, name, chunk_bytes)
        self._retired: list[Snapshot] = []
        self.queries = 0
        self.errors = 0
        self.reload_error = ""
        self._queryable = session.declare_queryable(self.key, self._on_query)

    @property
    def manifest(self) -> Manifest:
        return self._snap.manifest

    def _current(self) -> Snapshot:
        """The snapshot, re-read if the file changed (a bad new file keeps the old one)."""
        with self._lock:
            try:
                st = self.path.stat()
                if (st.st_mtime_ns, st.st_size) != self._snap.stat:
                    old, self._snap = self._snap, load_snapshot(self.path, self.name,
                                                                self.chunk_bytes)
                    self._retired.append(old)  # a chunk read may still be using it
                    while len(self._retired) > 2:
                        self._retired.pop(0).close()
                    self.reload_error = ""
            except (OSError, TableServeError) as exc:
                self.reload_error = str(exc)
            return self._snap

    def _on_query(self, query: Any) -> None:
        self.queries += 1
        try:
            params = query.parameters
            chunk = params.get("chunk")
            if chunk is None:
                query.reply(self.key, self._current().manifest.encode())
                return
            snap = self._snap  # chunks come from the snapshot the manifest announced
            want = params.get("sha256")
            if want != snap.manifest.sha256:
                snap = self._current()
            if want != snap.manifest.sha256:
                self.errors += 1
                query.reply_err(f"table changed (now sha256 {snap.manifest.sha256[:16]}...): "
                                "start the fetch again")
                return
            if not chunk.isdigit() or int(chunk) >= snap.manifest.n_chunks:
                self.errors += 1
                query.reply_err(f"no chunk {chunk!r} (the table has {snap.manifest.n_chunks})")
                return
            i = int(chunk)
            query.reply(self.key, snap.read(i * self.chunk_bytes, self.chunk_bytes))
        except Exception as exc:  # a bad query never kills the server
            self.errors += 1
            query.reply_err(f"server error: {type(exc).__name__}: {exc}")

    def close(self) -> None:
        self._queryable.undeclare()
        with self._lock:
            for snap in (*self._retired, self._snap):
                snap.close()
            self._retired.clear()

    def __enter__(self) -> TableServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def serve_table(session: Any, mission: str, path: str | Path, name: str = "orbit",
                chunk_bytes: int = CHUNK_BYTES) -> TableServer:
    """Start serving ``path`` as table ``name`` of ``mission`` on ``session``."""
    return TableServer(session, mission, path, name, chunk_bytes)
