"""``relay-companion table-fetch --out T --connect E``: fetch the orbit table from the GCS
over Zenoh, verify it (size, SHA-256, header and data checksums, map and params hashes) and
only then atomically replace the old file. The old table is kept on any failure.

Defaults come from the service's environment file (RELAY_TABLE, RELAY_PARAMS,
RELAY_MAP_HASH, RELAY_ZENOH_CONFIG), so on the board::

    set -a; . /etc/convoy-relay/companion.env; set +a
    relay-companion table-fetch && systemctl restart relay-companion
"""

from __future__ import annotations

import argparse
import os
import sys

from companion.orbit_table import table_params_hash
from companion.params import ParamsError, default_params_path, load_params
from companion.table_fetch import TableFetchError, fetch_table
from companion.zenoh_session import (
    ZenohConfigError,
    add_zenoh_arguments,
    open_session,
    options_from_args,
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    env = os.environ.get
    p.add_argument("--out", default=env("RELAY_TABLE") or None,
                   help="table file to replace (default $RELAY_TABLE)")
    p.add_argument("--params", default=env("RELAY_PARAMS") or None,
                   help="parameters the table must match (default $RELAY_PARAMS, else params/default.toml)")
    p.add_argument("--map-hash", default=env("RELAY_MAP_HASH") or None,
                   help="map hash the table must be built for (default $RELAY_MAP_HASH; unset: not checked)")
    p.add_argument("--any-params", action="store_true",
                   help="do not require the table's params hash to match --params")
    p.add_argument("--mission", default=None, help="mission name (default from params)")
    p.add_argument("--name", default="orbit", help="table name (default orbit)")
    p.add_argument("--timeout-s", type=float, default=10.0, help="per-query timeout (default 10 s)")
    add_zenoh_arguments(p)
    p.set_defaults(zenoh_config_env=env("RELAY_ZENOH_CONFIG") or None)


def run(args: argparse.Namespace) -> int:
    if not args.out:
        print("relay-companion table-fetch: --out (or $RELAY_TABLE) is required", file=sys.stderr)
        return 2
    if args.zenoh_config is None and not args.connect and args.zenoh_config_env:
        args.zenoh_config = args.zenoh_config_env
    try:
        params = load_params(args.params or default_params_path())
        mission = args.mission or params.mission.name
        opts = options_from_args(args)
        last = [-1]

        def progress(done: int, total: int) -> None:
            pct = int(100 * done / total)
            if pct // 10 != last[0] // 10 or done == total:
                print(f"  {done}/{total} bytes ({pct}%)", file=sys.stderr, flush=True)
                last[0] = pct

        with open_session(opts) as session:
            res = fetch_table(
                session, mission, args.out, name=args.name, expected_map_hash=args.map_hash,
                expected_params_hash=None if args.any_params else table_params_hash(params),
                timeout_s=args.timeout_s, progress=progress,
            )
    except (ParamsError, ZenohConfigError, TableFetchError, ValueError) as exc:
        print(f"relay-companion table-fetch: {exc}", file=sys.stderr)
        return 1
    m = res.manifest
    if res.replaced:
        print(f"table-fetch: {res.path} replaced ({m.size_bytes} bytes, sha256 {m.sha256[:16]}..., "
              f"map {m.map_hash[:12]}); restart the service to use it")
    else:
        print(f"table-fetch: {res.path} is already this table (sha256 {m.sha256[:16]}...)")
    return 0
