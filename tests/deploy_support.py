"""Helpers for the deploy/preflight tests: small real orbit tables and Zenoh peers."""

from __future__ import annotations

import socket
from pathlib import Path

import numpy as np

from companion.orbit_table import GridSpec, table_params_hash, write_table
from companion.params import Params

MAP_HASH = "a" * 64


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def make_table(path: Path, params: Params, *, map_hash: str = MAP_HASH, n: int = 120,
               height_m: float = 60.0, params_hash: str | None = None) -> Path:
    """A real table (the tables engineer's writer) on an n x n grid of 2 m cells about 0."""
    grid = GridSpec(origin_x_m=-n, origin_y_m=-n, step_m=2.0, nx=n, ny=n)
    off = np.zeros((n, n, 2))
    off[..., 0] = 10.0
    h = np.full((n, n), height_m)
    std = np.full((n, n), 0.5)
    valid = np.ones((n, n), dtype=bool)
    valid[:5, :5] = False
    return write_table(path, grid=grid, centre_offset_m=off, height_m=h, height_std_m=std,
                       valid=valid, map_hash=map_hash,
                       params_hash=params_hash or table_params_hash(params),
                       height_inflate_std=params.tables.height_inflate_std)
