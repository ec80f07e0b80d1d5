"""Orbit tables on the board: the file format, its pure-numpy writer and the loader.

A table maps a convoy position on a regular grid (1 m by default) to the desired orbit the
ground computed for it: the orbit centre as an offset from the convoy, the orbit height, the
GP predictive std of that height and a valid mask. The ground (``gcs_bridge.tables``) trains
the GP and calls :func:`write_table`; the board calls :meth:`OrbitTable.load` and
:meth:`OrbitTable.lookup`, which is nearest-node index arithmetic on a memory-mapped file (no
GP, no scikit-learn here).

File layout (format version 1, all little-endian)::

    0   8 B   magic b"CRORBTBL"
    8   u32   format version
    12  u32   header length L
    16  L B   header: UTF-8 JSON (grid, storage layout, hashes, GP hyper-parameters, meta)
    16+L 32 B SHA-256 of bytes [0, 16 + L)
    ... zero padding to a multiple of 4096
    records   float32 (n_cells + 1, 4): centre_dx_m, centre_dy_m, height_m, height_std_m
    mask      uint8   (n_cells + 1,):   1 = a valid orbit, 0 = none (records are NaN there)

Cells are stored tile by tile (``tile_cells`` x ``tile_cells`` cells per tile, row-major
inside a tile, tiles row-major), so a lookup touches one or two pages and a city-sized table
needs only the pages the convoy drives over in RAM. The last record is an always-invalid
sentinel that every out-of-table position maps to. The header carries ``data_sha256`` over
the data region and one CRC-32 per tile, used to say which tile is damaged.

The height returned by :meth:`OrbitTable.lookup` is ``height_m + k * height_std_m`` with
``k = height_inflate_std`` from the header (the ground's safety margin against the GP's
errors in narrow streets), unless the caller overrides ``k`` when loading.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import mmap
import os
import struct
import zlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.datatypes import OrbitLookup

MAGIC = b"CRORBTBL"
FORMAT_VERSION = 1
FIELDS = ("centre_dx_m", "centre_dy_m", "height_m", "height_std_m")
TABLE_PARAM_SECTIONS = ("feasible", "orbit", "tables")
_PRELUDE = struct.Struct("<8sII")
_ALIGN = 4096
_MAX_HEADER = 64 * 1024 * 1024
_DEFAULT_TILE_CELLS = 64
_SCALAR_MAX = 12
_UNPACK4 = struct.Struct("<4f").unpack_from
_PACK = [struct.Struct(f"={4 * n}d").pack for n in range(_SCALAR_MAX + 1)]
_NAN4 = (math.nan, math.nan, math.nan, math.nan)
_NDARRAY = np.ndarray
_F64 = np.dtype(np.float64)

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


_MakeLookup = Callable[[FloatArray, FloatArray, FloatArray, BoolArray], OrbitLookup]


def _lookup_maker() -> _MakeLookup:
    """A constructor of :class:`OrbitLookup` that skips the frozen dataclass's ``__init__``
    (four ``object.__setattr__`` calls, ~0.5 us of a ~8 us lookup) by setting the slots
    directly. Falls back to the plain constructor if OrbitLookup ever gains a
    ``__post_init__`` or loses its slots."""
    names = ("centre_xy_m", "height_m", "std_m", "valid")
    slots = getattr(OrbitLookup, "__slots__", ())
    if hasattr(OrbitLookup, "__post_init__") or tuple(slots) != names:
        return OrbitLookup
    new = object.__new__
    set_c, set_h, set_s, set_v = (OrbitLookup.__dict__[f].__set__ for f in names)

    def make(c: FloatArray, h: FloatArray, s: FloatArray, v: BoolArray) -> OrbitLookup:
        o: OrbitLookup = new(OrbitLookup)
        set_c(o, c)
        set_h(o, h)
        set_s(o, s)
        set_v(o, v)
        return o

    return make


_new_lookup = _lookup_maker()


class TableError(ValueError):
    """An orbit table file is unreadable, damaged, of another version or for another map."""


#: ``[tables]`` keys that take part in the hash only when ``exact_band_m`` > 0 (off, the
#: table is the same as before they existed, and so is its hash)
_BAND_KEYS = ("exact_band_m", "exact_step_m")


def table_params_hash(params: Any) -> str:
    """The hash of the parameter sections a table depends on (``companion.params.Params``)."""
    d = params.section_dict(*TABLE_PARAM_SECTIONS)
    t = d.get("tables")
    if isinstance(t, dict) and not t.get("exact_jump_m", 0):
        t = d["tables"] = {k: v for k, v in t.items() if k != "exact_jump_m"}
    if isinstance(t, dict) and not t.get("exact_band_m", 0) and not t.get("exact_jump_m", 0):
        d["tables"] = {k: v for k, v in t.items() if k not in _BAND_KEYS}
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()


@dataclass(frozen=True, slots=True)
class GridSpec:
    """The lookup grid: node (i, j) sits at (origin_x_m + j step_m, origin_y_m + i step_m)."""

    origin_x_m: float
    origin_y_m: float
    step_m: float
    nx: int
    ny: int

    def node_xy(self) -> tuple[FloatArray, FloatArray]:
        """Node coordinates along x (nx,) and y (ny,)."""
        xs = self.origin_x_m + self.step_m * np.arange(self.nx, dtype=np.float64)
        ys = self.origin_y_m + self.step_m * np.arange(self.ny, dtype=np.float64)
        return xs, ys


def _tiles(n: int, t: int) -> int:
    return -(-n // t)


def _layout(grid: GridSpec, tile_cells: int) -> tuple[int, int, int]:
    ntx, nty = _tiles(grid.nx, tile_cells), _tiles(grid.ny, tile_cells)
    return ntx, nty, ntx * nty * tile_cells * tile_cells


def _to_tiled(a: NDArray[Any], t: int, ntx: int, nty: int, fill: float) -> NDArray[Any]:
    """(ny, nx, ...) row-major -> (nty * ntx * t * t, ...) tile-major, padded with ``fill``."""
    ny, nx = a.shape[:2]
    rest = a.shape[2:]
    pad = np.full((nty * t, ntx * t, *rest), fill, dtype=a.dtype)
    pad[:ny, :nx] = a
    tiled = pad.reshape(nty, t, ntx, t, *rest).swapaxes(1, 2)
    return np.ascontiguousarray(tiled).reshape(nty * ntx * t * t, *rest)


def write_table(
    path: str | Path,
    *,
    grid: GridSpec,
    centre_offset_m: ArrayLike,
    height_m: ArrayLike,
    height_std_m: ArrayLike,
    valid: ArrayLike,
    map_hash: str,
    params_hash: str,
    height_inflate_std: float,
    gp: Mapping[str, Any] | None = None,
    meta: Mapping[str, Any] | None = None,
    tile_cells: int = _DEFAULT_TILE_CELLS,
) -> Path:
    """Write a table atomically (temporary file, then rename). Arrays are (ny, nx) on
    ``grid`` (``centre_offset_m`` is (ny, nx, 2)); cells where ``valid`` is False are stored
    as NaN whatever the arrays hold there. Returns the path written."""
    off = np.asarray(centre_offset_m, dtype=np.float64)
    h = np.asarray(height_m, dtype=np.float64)
    s = np.asarray(height_std_m, dtype=np.float64)
    ok = np.asarray(valid, dtype=bool)
    shape = (grid.ny, grid.nx)
    for name, arr, want in (
        ("centre_offset_m", off, (*shape, 2)),
        ("height_m", h, shape),
        ("height_std_m", s, shape),
        ("valid", ok, shape),
    ):
        if arr.shape != want:
            raise TableError(f"write_table: {name} has shape {arr.shape}, expected {want}")
    if not (grid.nx > 0 and grid.ny > 0 and grid.step_m > 0 and math.isfinite(grid.step_m)):
        raise TableError(f"write_table: bad grid {grid}")
    if not (1 <= tile_cells <= 4096):
        raise TableError(f"write_table: tile_cells must be in [1, 4096], got {tile_cells}")
    if not (math.isfinite(height_inflate_std) and height_inflate_std >= 0):
        raise TableError(f"write_table: height_inflate_std must be >= 0, got {height_inflate_std}")
    rec = np.stack([off[..., 0], off[..., 1], h, s], axis=-1)
    finite = np.isfinite(rec).all(axis=-1)
    bad = ok & ~finite
    if bad.any():
        i, j = np.argwhere(bad)[0]
        raise TableError(f"write_table: valid cell (row {i}, col {j}) has a non-finite value")
    if (ok & (s < 0)).any():
        raise TableError("write_table: height_std_m must be >= 0 where valid")
    rec[~ok] = np.nan
    ntx, nty, n_cells = _layout(grid, tile_cells)
    rec_t = _to_tiled(rec.astype("<f4"), tile_cells, ntx, nty, np.nan)
    mask_t = _to_tiled(ok.astype(np.uint8), tile_cells, ntx, nty, 0)
    rec_t = np.concatenate([rec_t, np.full((1, 4), np.nan, dtype="<f4")])
    mask_t = np.concatenate([mask_t, np.zeros(1, dtype=np.uint8)])
    rec_bytes, mask_bytes = rec_t.tobytes(), mask_t.tobytes()
    per_tile = tile_cells * tile_cells
    crcs = [
        [
            zlib.crc32(rec_bytes[k * per_tile * 16 : (k + 1) * per_tile * 16]),
            zlib.crc32(mask_bytes[k * per_tile : (k + 1) * per_tile]),
        ]
        for k in range(ntx * nty)
    ]
    data = rec_bytes + mask_bytes
    header: dict[str, Any] = {
        "format": "convoy-relay orbit table",
        "version": FORMAT_VERSION,
        "map_hash": str(map_hash),
        "params_hash": str(params_hash),
        "grid": {
            "origin_x_m": float(grid.origin_x_m),
            "origin_y_m": float(grid.origin_y_m),
            "step_m": float(grid.step_m),
            "nx": int(grid.nx),
            "ny": int(grid.ny),
        },
        "storage": {
            "tile_cells": int(tile_cells),
            "n_tiles_x": ntx,
            "n_tiles_y": nty,
            "n_records": n_cells + 1,
            "records_dtype": "<f4",
            "mask_dtype": "|u1",
        },
        "fields": list(FIELDS),
        "lookup": "nearest",
        "height_inflate_std": float(height_inflate_std),
        "n_valid": int(ok.sum()),
        "gp": dict(gp or {}),
        "meta": dict(meta or {}),
        "data_sha256": hashlib.sha256(data).hexdigest(),
        "tile_crc32": crcs,
    }
    blob = json.dumps(header, sort_keys=True, allow_nan=False).encode("utf-8")
    head = _PRELUDE.pack(MAGIC, FORMAT_VERSION, len(blob)) + blob
    head += hashlib.sha256(head).digest()
    head += b"\0" * (-len(head) % _ALIGN)
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + f".tmp{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            f.write(head)
            f.write(data)
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            tmp.unlink()
    return out


def _need(d: Mapping[str, Any], key: str, typ: type | tuple[type, ...], where: str) -> Any:
    if key not in d:
        raise TableError(f"{where}: header has no '{key}'")
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, typ):
        raise TableError(f"{where}: header '{key}' has the wrong type ({type(v).__name__})")
    return v


def _parse_header(path: Path, raw: bytes) -> dict[str, Any]:
    try:
        header = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise TableError(f"{path}: header is not valid JSON ({exc})") from exc
    if not isinstance(header, dict):
        raise TableError(f"{path}: header is not a JSON object")
    return header


class OrbitTable:
    """A loaded, validated, memory-mapped orbit table; an ``OrbitSource``.

    Use :meth:`load`; close with :meth:`close` or a ``with`` block.
    """

    def __init__(
        self,
        path: Path,
        header: dict[str, Any],
        buf: mmap.mmap | bytes,
        offsets: tuple[int, int],
        height_inflate_std: float,
    ) -> None:
        self.path = path
        self.header = header
        g = header["grid"]
        self.grid = GridSpec(
            float(g["origin_x_m"]), float(g["origin_y_m"]), float(g["step_m"]), g["nx"], g["ny"]
        )
        self.map_hash: str = header["map_hash"]
        self.params_hash: str = header["params_hash"]
        self.height_inflate_std = float(height_inflate_std)
        n_rec = int(header["storage"]["n_records"])
        self._mm = buf if isinstance(buf, mmap.mmap) else None
        self._buf = buf
        self._rec_off, self._mask_off = offsets
        self._rec = np.frombuffer(buf, dtype="<f4", count=n_rec * 4, offset=self._rec_off)
        self._rec = self._rec.reshape(n_rec, 4)
        self._mask = np.frombuffer(buf, dtype=np.bool_, count=n_rec, offset=self._mask_off)
        self._open = True
        t = int(header["storage"]["tile_cells"])
        ntx = int(header["storage"]["n_tiles_x"])
        sentinel = int(header["storage"]["n_records"]) - 1
        self._sentinel = sentinel
        # Index arithmetic: node (iy, jx) is record col[jx + 1] + row[iy + 1]; entries 0 and
        # n + 1 are sentinels whose sums land at or past the sentinel record (take clips).
        jx = np.arange(self.grid.nx, dtype=np.intp)
        iy = np.arange(self.grid.ny, dtype=np.intp)
        col = (jx // t) * t * t + jx % t
        row = (iy // t) * ntx * t * t + (iy % t) * t
        self._col = np.concatenate([[sentinel], col, [sentinel]]).astype(np.intp)
        self._row = np.concatenate([[sentinel], row, [sentinel]]).astype(np.intp)
        self._inv = 1.0 / self.grid.step_m
        # g = xy * inv - shift is node index + 1.5: floor(g) - 1 is the nearest node.
        self._shift_x = self.grid.origin_x_m * self._inv - 1.5
        self._shift_y = self.grid.origin_y_m * self._inv - 1.5
        self._hi_x = self.grid.nx + 1.0
        self._hi_y = self.grid.ny + 1.0
        self._vec: dict[int, tuple[FloatArray, FloatArray, FloatArray, FloatArray]] = {}
        # Scalar path (few positions): plain Python on the mapped bytes, byte offsets.
        self._col_b: list[int] = [0, *(self._rec_off + 16 * col).tolist(), 0]
        self._row_b: list[int] = [0, *(16 * row).tolist(), 0]

    # ------------------------------------------------------------------ loading
    @classmethod
    def load(
        cls,
        path: str | Path,
        expected_map_hash: str | None = None,
        expected_params_hash: str | None = None,
        *,
        height_inflate_std: float | None = None,
        verify_data: bool = True,
        mmap_file: bool = True,
    ) -> OrbitTable:
        """Open and validate a table. Raises :class:`TableError` saying what is wrong.

        Checked: magic, format version, header checksum and schema, file length (truncated
        or trailing bytes), map and params hashes when given, and (``verify_data``) the data
        checksum, naming the damaged tile, and that the mask and values agree. With
        ``mmap_file`` the data stay on disk and pages are read as lookups touch them.
        """
        p = Path(path)
        try:
            f = open(p, "rb")  # noqa: SIM115 - kept open for the mmap's lifetime below
        except OSError as exc:
            raise TableError(f"{p}: cannot open orbit table ({exc.strerror or exc})") from exc
        mm: mmap.mmap | None = None
        try:
            size = os.fstat(f.fileno()).st_size
            prelude = f.read(_PRELUDE.size)
            if len(prelude) < _PRELUDE.size:
                raise TableError(
                    f"{p}: truncated: {size} bytes, shorter than the {_PRELUDE.size}-byte prelude"
                )
            magic, version, hlen = _PRELUDE.unpack(prelude)
            if magic != MAGIC:
                raise TableError(f"{p}: not an orbit table (magic {magic!r}, expected {MAGIC!r})")
            if version != FORMAT_VERSION:
                raise TableError(
                    f"{p}: table format version {version}, this loader reads version "
                    f"{FORMAT_VERSION}; rebuild it with 'relay-gcs tables build'"
                )
            if hlen > _MAX_HEADER:
                raise TableError(f"{p}: header length {hlen} is implausible (damaged prelude?)")
            raw = f.read(hlen + 32)
            if len(raw) < hlen + 32:
                raise TableError(
                    f"{p}: truncated: {size} bytes, the header alone needs {_PRELUDE.size + hlen + 32}"
                )
            blob, digest = raw[:hlen], raw[hlen:]
            if hashlib.sha256(prelude + blob).digest() != digest:
                raise TableError(f"{p}: header checksum mismatch (header damaged)")
            header = _parse_header(p, blob)
            rec_off, mask_off, end = _check_header(p, header, _PRELUDE.size + hlen + 32)
            if size < end:
                raise TableError(f"{p}: truncated: {size} bytes, the table needs {end}")
            if size > end:
                raise TableError(f"{p}: {size - end} unexpected trailing bytes after the table")
            if expected_map_hash is not None and header["map_hash"] != expected_map_hash:
                raise TableError(
                    f"{p}: built for another map (map hash {header['map_hash'][:16]}..., "
                    f"expected {expected_map_hash[:16]}...); rebuild it for this map"
                )
            if expected_params_hash is not None and header["params_hash"] != expected_params_hash:
                raise TableError(
                    f"{p}: built with other parameters (params hash "
                    f"{header['params_hash'][:16]}..., expected {expected_params_hash[:16]}...)"
                )
            n_rec = int(header["storage"]["n_records"])
            buf: Any
            if mmap_file:
                mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
                buf = mm
            else:
                f.seek(0)
                buf = f.read()
            if verify_data:
                records = np.frombuffer(buf, dtype="<f4", count=n_rec * 4, offset=rec_off)
                mask = np.frombuffer(buf, dtype=np.uint8, count=n_rec, offset=mask_off)
                _verify_data(p, header, buf, rec_off, end, records.reshape(n_rec, 4), mask)
                del records, mask
        except TableError:
            if mm is not None:
                with contextlib.suppress(BufferError):  # views in the traceback: GC closes it
                    mm.close()
            raise
        finally:
            f.close()
        k = header["height_inflate_std"] if height_inflate_std is None else height_inflate_std
        if not (math.isfinite(k) and k >= 0):
            raise TableError(f"{p}: height_inflate_std must be >= 0, got {k}")
        return cls(p, header, buf, (rec_off, mask_off), float(k))

    def close(self) -> None:
        """Drop the mapping; later lookups come back all invalid."""
        self._open = False
        n = self._sentinel + 1
        self._rec = np.full((n, 4), np.nan, dtype=np.float32)
        self._mask = np.zeros(n, dtype=np.bool_)
        self._buf = b""
        mm, self._mm = self._mm, None
        if mm is not None:
            with contextlib.suppress(BufferError):  # a view is still held; the GC closes it
                mm.close()

    def __enter__(self) -> OrbitTable:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ lookup
    def _vec_consts(self, n: int) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        c = self._vec.get(n)
        if c is None:
            if len(self._vec) > 64:
                self._vec.clear()
            c = (
                np.full((n, 2), self._inv),
                np.tile([self._shift_x, self._shift_y], (n, 1)),
                np.tile([self._hi_x, self._hi_y], (n, 1)),
                np.full(n, self.height_inflate_std),
            )
            self._vec[n] = c
        return c

    def _flat(self, xy: FloatArray) -> NDArray[np.intp]:
        """Record index of the nearest node per position; >= sentinel off the grid/NaN."""
        scale, shift, hi, _ = self._vec_consts(xy.shape[0])
        g = np.multiply(xy, scale)
        g -= shift
        np.fmax(g, 0.0, out=g)  # NaN and below the grid -> 0 (sentinel)
        np.fmin(g, hi, out=g)  # above the grid -> n + 1 (sentinel)
        gi = g.astype(np.intp)
        flat: NDArray[np.intp] = self._col[gi[:, 0]]
        flat += self._row[gi[:, 1]]
        return flat

    def lookup(self, xy_m: NDArray[np.float64]) -> OrbitLookup:
        """Desired orbits for convoy positions ``xy_m`` (N, 2) (or one (2,) position).

        Nearest grid node (no interpolation); the centre is the query position plus the
        node's stored offset, the height the node's GP mean plus k times its std. A position
        more than half a step off the grid, at a masked node, or NaN/inf comes back invalid
        with NaN fields. Few positions take a plain-Python path (cheaper than numpy's
        per-call overhead), many a vectorised one; both give identical results.
        """
        # a float64 ndarray as is (np.asarray's own check costs ~0.2 us of a ~8 us call)
        xy = xy_m if type(xy_m) is _NDARRAY and xy_m.dtype is _F64 else np.asarray(xy_m, _F64)
        shape = xy.shape
        if len(shape) != 2 or shape[1] != 2:
            if shape != (2,):
                raise ValueError(f"lookup: xy_m must be (N, 2), got shape {np.shape(xy_m)}")
            xy = xy.reshape(1, 2)
        if xy.shape[0] <= _SCALAR_MAX and self._open:
            return self._lookup_scalar(xy)
        return self._lookup_vec(xy)

    def _lookup_vec(self, xy: FloatArray) -> OrbitLookup:
        flat = self._flat(xy)
        r = self._rec.take(flat, axis=0, mode="clip").astype(np.float64)
        centre = r[:, :2]
        centre += xy
        std = r[:, 3]
        height = np.multiply(std, self._vec_consts(xy.shape[0])[3])
        height += r[:, 2]
        return OrbitLookup(centre, height, std, self._mask.take(flat, mode="clip"))

    def _lookup_scalar(self, xy: FloatArray) -> OrbitLookup:
        # Plain Python on the mapped bytes: per position two multiply-adds, one bounds test,
        # two list look-ups and one 16-byte unpack (math.floor, not int(): 3x cheaper call).
        inv, sx, sy, hx, hy = self._inv, self._shift_x, self._shift_y, self._hi_x, self._hi_y
        k, col, row, buf = self.height_inflate_std, self._col_b, self._row_b, self._buf
        unpack, floor, nan4 = _UNPACK4, math.floor, _NAN4
        out: list[float] = []
        for x, y in xy.tolist():
            gx = x * inv - sx
            gy = y * inv - sy
            if 1.0 <= gx < hx and 1.0 <= gy < hy:  # False for NaN
                # masked records are all NaN (checked at load), so they come out NaN
                dx, dy, h, s = unpack(buf, col[floor(gx)] + row[floor(gy)])
                out += (x + dx, y + dy, h + s * k, s)
            else:
                out += nan4
        n = len(out) >> 2
        # one struct pack into a fresh (writable) buffer: cheaper than array('d', list) or
        # np.array(list) for a few dozen floats
        a: FloatArray = _NDARRAY((n, 4), _F64, bytearray(_PACK[n](*out)))
        at = a.T  # integer rows of the transpose: cheaper views than a[:, 2]
        std = at[3]
        valid: BoolArray = std == std  # std is NaN exactly where invalid
        return _new_lookup(a[:, :2], at[2], std, valid)

    def lookup_raw(self, xy_m: NDArray[np.float64]) -> tuple[FloatArray, BoolArray, FloatArray]:
        """(records (N, 4) as stored: dx, dy, height mean, height std; valid (N,); the node
        coordinates (N, 2)) -- for fidelity checks and tools."""
        xy = np.asarray(xy_m, dtype=np.float64).reshape(-1, 2)
        flat = self._flat(xy)
        rec = self._rec.take(flat, axis=0, mode="clip").astype(np.float64)
        return rec, self._mask.take(flat, mode="clip"), self.node_of(xy)

    def node_of(self, xy_m: NDArray[np.float64]) -> FloatArray:
        """Coordinates of the grid node nearest each position (no bounds check)."""
        xy = np.asarray(xy_m, dtype=np.float64).reshape(-1, 2)
        o = np.array([self.grid.origin_x_m, self.grid.origin_y_m])
        return np.asarray(np.rint((xy - o) / self.grid.step_m) * self.grid.step_m + o)

    def to_grid(self) -> tuple[FloatArray, BoolArray]:
        """The whole table as row-major arrays: records (ny, nx, 4) and valid (ny, nx).
        Reads every page: for tools and tests, not for the board."""
        xs, ys = self.grid.node_xy()
        xx, yy = np.meshgrid(xs, ys)
        rec, valid, _ = self.lookup_raw(np.column_stack([xx.ravel(), yy.ravel()]))
        shape = (self.grid.ny, self.grid.nx)
        return rec.reshape(*shape, 4), valid.reshape(shape)

    @property
    def bounds_m(self) -> tuple[float, float, float, float]:
        """(x_min, y_min, x_max, y_max) of the grid nodes."""
        g = self.grid
        return (
            g.origin_x_m,
            g.origin_y_m,
            g.origin_x_m + (g.nx - 1) * g.step_m,
            g.origin_y_m + (g.ny - 1) * g.step_m,
        )

    def __repr__(self) -> str:
        g = self.grid
        return (
            f"OrbitTable({str(self.path)!r}, {g.nx}x{g.ny} @ {g.step_m} m, "
            f"map {self.map_hash[:12]}, k={self.height_inflate_std})"
        )


def _check_header(path: Path, h: dict[str, Any], head_end: int) -> tuple[int, int, int]:
    """Schema of a version-1 header; returns (records offset, mask offset, file end)."""
    w = str(path)
    _need(h, "version", int, w)
    if h["version"] != FORMAT_VERSION:
        raise TableError(f"{w}: header version {h['version']} disagrees with the prelude")
    _need(h, "map_hash", str, w)
    _need(h, "params_hash", str, w)
    _need(h, "data_sha256", str, w)
    k = _need(h, "height_inflate_std", (int, float), w)
    g = _need(h, "grid", dict, w)
    s = _need(h, "storage", dict, w)
    for key in ("origin_x_m", "origin_y_m", "step_m"):
        v = _need(g, key, (int, float), w + " grid")
        if not math.isfinite(v):
            raise TableError(f"{w}: grid {key} is not finite")
    for key in ("nx", "ny"):
        if _need(g, key, int, w + " grid") < 1:
            raise TableError(f"{w}: grid {key} must be >= 1")
    if g["step_m"] <= 0:
        raise TableError(f"{w}: grid step_m must be > 0")
    if k < 0:
        raise TableError(f"{w}: height_inflate_std must be >= 0")
    t = _need(s, "tile_cells", int, w + " storage")
    if not 1 <= t <= 4096:
        raise TableError(f"{w}: storage tile_cells {t} out of range")
    ntx = _need(s, "n_tiles_x", int, w + " storage")
    nty = _need(s, "n_tiles_y", int, w + " storage")
    if ntx != _tiles(g["nx"], t) or nty != _tiles(g["ny"], t):
        raise TableError(f"{w}: storage tile counts disagree with the grid shape")
    n_rec = _need(s, "n_records", int, w + " storage")
    if n_rec != ntx * nty * t * t + 1:
        raise TableError(f"{w}: storage n_records disagrees with the tile layout")
    if s.get("records_dtype") != "<f4" or s.get("mask_dtype") != "|u1":
        raise TableError(f"{w}: unsupported storage dtypes")
    if h.get("fields") != list(FIELDS):
        raise TableError(f"{w}: unexpected record fields {h.get('fields')!r}")
    crcs = _need(h, "tile_crc32", list, w)
    if len(crcs) != ntx * nty:
        raise TableError(f"{w}: {len(crcs)} tile checksums for {ntx * nty} tiles")
    if not all(isinstance(c, list) and len(c) == 2 and all(
            isinstance(x, int) and not isinstance(x, bool) for x in c) for c in crcs):
        raise TableError(f"{w}: tile_crc32 entries must be [records crc, mask crc] integers")
    rec_off = head_end + (-head_end % _ALIGN)
    mask_off = rec_off + n_rec * 16
    return rec_off, mask_off, mask_off + n_rec


def _verify_data(
    path: Path,
    header: dict[str, Any],
    buf: Any,
    rec_off: int,
    end: int,
    records: NDArray[np.float32],
    mask: NDArray[np.uint8],
) -> None:
    view = memoryview(buf)
    digest = hashlib.sha256()
    chunk = 8 * 1024 * 1024
    for a in range(rec_off, end, chunk):
        digest.update(view[a : min(a + chunk, end)])
    view.release()
    s = header["storage"]
    t, ntx = int(s["tile_cells"]), int(s["n_tiles_x"])
    per = t * t
    if digest.hexdigest() != header["data_sha256"]:
        rec_b = records.view(np.uint8).reshape(-1)
        for k, (rc, mc) in enumerate(header["tile_crc32"]):
            if zlib.crc32(rec_b[k * per * 16 : (k + 1) * per * 16].tobytes()) != rc:
                raise TableError(
                    f"{path}: data checksum mismatch: records of tile "
                    f"(row {k // ntx}, col {k % ntx}) are damaged"
                )
            if zlib.crc32(mask[k * per : (k + 1) * per].tobytes()) != mc:
                raise TableError(
                    f"{path}: data checksum mismatch: valid mask of tile "
                    f"(row {k // ntx}, col {k % ntx}) is damaged"
                )
        raise TableError(f"{path}: data checksum mismatch (sentinel record damaged)")
    n = records.shape[0]
    step = max(per, (chunk // 16 // per) * per)
    for a in range(0, n, step):
        m = mask[a : a + step]
        r = records[a : a + step]
        if (m > 1).any():
            raise TableError(f"{path}: valid mask holds values other than 0/1")
        fin = np.isfinite(r).all(axis=1)
        if (fin != (m == 1)).any() or (r[m == 1, 3] < 0).any():
            raise TableError(f"{path}: records disagree with the valid mask")
    if mask[n - 1] != 0:
        raise TableError(f"{path}: sentinel record is marked valid")
