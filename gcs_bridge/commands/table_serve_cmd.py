"""``relay-gcs table-serve --table T``: serve an orbit table to the UAVs over Zenoh.

The companions fetch it with ``relay-companion table-fetch`` (checksum-verified, atomic
replace). The file is re-read when it changes on disk (rebuild it in place and the next
fetch gets the new one).

Example::

    relay-gcs table-serve --table tables/rotterdam.table --listen tcp/0.0.0.0:7447
"""

from __future__ import annotations

import argparse
import sys
import threading
import time

from companion.params import ParamsError, default_params_path, load_params
from companion.zenoh_session import (
    ZenohConfigError,
    add_zenoh_arguments,
    open_session,
    options_from_args,
)
from gcs_bridge.table_server import TableServeError, serve_table


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--table", required=True, help="orbit table file to serve")
    p.add_argument("--name", default="orbit", help="table name in the key expression (default orbit)")
    p.add_argument("--params", default=None, help="TOML parameters (mission name); default params/default.toml")
    p.add_argument("--mission", default=None, help="mission name (Zenoh prefix; default from params)")
    p.add_argument("--for-s", type=float, default=None, metavar="SECONDS",
                   help="stop after this many seconds (default: until Ctrl-C)")
    add_zenoh_arguments(p)


def run(args: argparse.Namespace) -> int:
    try:
        mission = args.mission or load_params(args.params or default_params_path()).mission.name
        opts = options_from_args(args)
        with open_session(opts) as session, serve_table(session, mission, args.table, args.name) as srv:
            m = srv.manifest
            print(f"serving {args.table} on {srv.key}: {m.size_bytes} bytes in {m.n_chunks} "
                  f"chunks, sha256 {m.sha256[:16]}..., params {m.params_hash[:12]}\n"
                  f"  map hash (RELAY_MAP_HASH on the boards): {m.map_hash}", flush=True)
            stop = threading.Event()
            t_end = None if args.for_s is None else time.monotonic() + args.for_s
            while not stop.wait(1.0 if t_end is None else max(0.0, min(1.0, t_end - time.monotonic()))):
                if srv.reload_error:
                    print(f"table-serve: {srv.reload_error} (still serving the last good one)",
                          file=sys.stderr, flush=True)
                if t_end is not None and time.monotonic() >= t_end:
                    break
            print(f"table-serve: stopped after {srv.queries} queries ({srv.errors} refused)")
    except (ParamsError, ZenohConfigError, TableServeError, ValueError) as exc:
        print(f"relay-gcs table-serve: {exc}", file=sys.stderr)
        return 2
    return 0
