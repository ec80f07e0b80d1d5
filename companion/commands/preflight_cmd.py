"""``relay-companion preflight --params P --table T --mavlink CONN [--signing-key FILE]
[--zenoh-config CFG] [--connect E]``: is this board fit to fly? One plain verdict per check, in order
(PX4: one more per parameter, indented under the autopilot's); exit 0 only if every check passes
or only warns (1 if any fails, 2 for a usage error).

Defaults come from the service's environment file, so on the board (service stopped: the
serial port can only be opened once)::

    set -a; . /etc/convoy-relay/companion.env; set +a; relay-companion preflight
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from companion.cliutil import env_flag
from companion.no_fly import MAX_ZONES
from companion.preflight import (
    WARN,
    Check,
    check_autopilot,
    check_no_fly,
    check_params,
    check_solver,
    check_table,
    check_zenoh,
)
from companion.zenoh_session import add_zenoh_arguments, options_from_args


def add_arguments(p: argparse.ArgumentParser) -> None:
    env = os.environ.get
    p.add_argument("--params", default=env("RELAY_PARAMS") or None, help="parameter file ($RELAY_PARAMS)")
    p.add_argument("--table", default=env("RELAY_TABLE") or None, help="orbit table file ($RELAY_TABLE)")
    p.add_argument("--mavlink", default=env("RELAY_MAVLINK") or None,
                   help="autopilot link, e.g. /dev/serial0,921600 or udpout:127.0.0.1:14550 ($RELAY_MAVLINK)")
    p.add_argument("--autopilot", default=env("RELAY_AUTOPILOT") or "ardupilot",
                   choices=["ardupilot", "px4"], help="expected firmware ($RELAY_AUTOPILOT; default ardupilot)")
    p.add_argument("--map-hash", default=env("RELAY_MAP_HASH") or None,
                   help="map hash the table must be built for ($RELAY_MAP_HASH)")
    p.add_argument("--signing-key", default=env("RELAY_SIGNING_KEY") or None, metavar="FILE",
                   help="MAVLink2 signing key file, as for 'run' (mode 0600: 64 hex digits, 32 raw "
                        "bytes or a MAVProxy passphrase); needed when the autopilot requires "
                        "signing ($RELAY_SIGNING_KEY)")
    p.add_argument("--signing-allow-unsigned", action="store_true",
                   help="with --signing-key: still accept unsigned replies")
    p.add_argument("--no-fly", default=env("RELAY_NO_FLY") or None, metavar="FILE",
                   help="no-fly zone file, as relay-companion run --no-fly ($RELAY_NO_FLY)")
    p.add_argument("--gcs-no-fly", action="store_const", const="1",
                   default=env("RELAY_GCS_NO_FLY") or "",
                   help="as relay-companion run --gcs-no-fly: time the NMPC with every zone slot "
                        "a GCS set may fill ($RELAY_GCS_NO_FLY=1)")
    p.add_argument("--mavlink-timeout-s", type=float, default=10.0, help="wait this long for the autopilot")
    p.add_argument("--zenoh-timeout-s", type=float, default=5.0, help="wait this long for a Zenoh peer")
    p.add_argument("--solver-ticks", type=int, default=20, help="sample ticks to time (default 20)")
    p.add_argument("--json", action="store_true", help="print the results as JSON instead")
    add_zenoh_arguments(p)
    p.set_defaults(zenoh_config_env=env("RELAY_ZENOH_CONFIG") or None)


def _line(c: Check) -> str:
    out = f"[{c.verdict}] {c.name:<10} {c.detail}"
    for prob in c.problems:
        out += f"\n{'':7}{'':<10} - {prob}"
    for verdict, text in c.items:
        out += f"\n{'':7}{'':<10} [{verdict}] {text}"
    return out


def run(args: argparse.Namespace) -> int:
    missing = [f"--{n}" for n in ("params", "table", "mavlink") if not getattr(args, n)]
    if missing:
        print(f"relay-companion preflight: {', '.join(missing)} required (or set the RELAY_* "
              "variables of /etc/convoy-relay/companion.env)", file=sys.stderr)
        return 2
    if args.signing_allow_unsigned and not args.signing_key:
        print("relay-companion preflight: --signing-allow-unsigned needs --signing-key FILE",
              file=sys.stderr)
        return 2
    try:
        gcs = env_flag("RELAY_GCS_NO_FLY", args.gcs_no_fly)
    except ValueError as exc:
        print(f"relay-companion preflight: {exc}", file=sys.stderr)
        return 2
    if args.solver_ticks < 1:
        print("relay-companion preflight: --solver-ticks must be >= 1", file=sys.stderr)
        return 2
    if args.zenoh_config is None and not args.connect and args.zenoh_config_env:
        args.zenoh_config = args.zenoh_config_env
    results: list[Check] = []

    def emit(c: Check) -> None:
        results.append(c)
        if not args.json:
            print(_line(c), flush=True)

    if not args.json:
        print("relay-companion preflight")
    c, params = check_params(args.params)
    emit(c)
    c, table = check_table(args.table, params, args.map_hash)
    emit(c)
    try:
        c, zones = check_no_fly(args.no_fly, table)
        emit(c)
        grown = (zones.grown(params.companion.no_fly_margin_m)
                 if zones is not None and params is not None else ())
        emit(check_solver(params, table, ticks=args.solver_ticks, no_fly=grown,
                          slots=MAX_ZONES if gcs else None))
    finally:
        if table is not None:
            table.close()
    emit(check_autopilot(args.mavlink, params, args.autopilot, args.mavlink_timeout_s,
                         signing_key=args.signing_key,
                         allow_unsigned=args.signing_allow_unsigned))
    emit(check_zenoh(options_from_args(args), params.mission.name if params else None,
                     args.zenoh_timeout_s))
    bad = [c.name for c in results if not c.ok]
    warned = [c.name for c in results if c.verdict == WARN]
    if args.json:
        print(json.dumps({"fit_to_fly": not bad, "warnings": warned, "checks": [
            {"name": c.name, "verdict": c.verdict, "detail": c.detail, "problems": list(c.problems),
             "items": [{"verdict": v, "text": t} for v, t in c.items],
             "data": c.data} for c in results]}, indent=2, default=str))
    elif bad:
        print(f"NOT FIT TO FLY: {len(bad)} of {len(results)} checks did not pass ({', '.join(bad)})")
    else:
        print(f"FIT TO FLY: all {len(results)} checks passed"
              + (f", with warnings ({', '.join(warned)}): read the [WARN] lines" if warned else ""))
    return 1 if bad else 0
