"""``relay-gcs no-fly FILE``: publish a no-fly zone file to every companion run with
``--gcs-no-fly``, again whenever the file changes.

Examples::

    relay-gcs no-fly zones.toml --connect tcp/127.0.0.1:7447
    relay-gcs no-fly params/no-fly-case1.toml --listen tcp/127.0.0.1:7447 --period 0.5
"""

from __future__ import annotations

import argparse
import sys
import threading
from pathlib import Path

from companion import messages as m
from companion.no_fly import NoFlyError
from companion.params import ParamsError, default_params_path, load_params
from companion.zenoh_session import (
    ZenohConfigError,
    add_zenoh_arguments,
    open_session,
    options_from_args,
)
from gcs_bridge.commands.convoy_cmd import parse_origin
from gcs_bridge.no_fly_pub import ZoneFile, default_state_path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", metavar="FILE",
                   help="no-fly zone file ([[zone]] tables, the board's format: docs/deployment.md); "
                        "re-read when it changes, an empty file lifts the GCS's zones")
    p.add_argument("--params", default=None, help="TOML parameters (mission name); default params/default.toml")
    p.add_argument("--mission", default=None, help="mission name (Zenoh prefix; default from params)")
    p.add_argument("--origin", default=None, metavar="LAT,LON[,ALT]",
                   help="WGS84 origin of the map frame, for lat_deg/lon_deg centres (default: the default map's)")
    p.add_argument("--period", type=float, default=1.0,
                   help="publish the set in force (and look at the file) every this many seconds (default 1)")
    p.add_argument("--count", type=int, default=None, help="stop after this many publications")
    p.add_argument("--quiet", action="store_true", help="only changes and errors")
    p.add_argument("--state", default=None, metavar="FILE",
                   help="where the last set's number and stamp are kept, so a restart continues "
                        "past them (default: .FILE.last-set.json beside the zone file)")
    p.add_argument("--no-state", action="store_true",
                   help="keep no state: a restart numbers from set 1 on the wall clock")
    add_zenoh_arguments(p)


def _err(msg: str) -> int:
    print(f"relay-gcs no-fly: error: {msg}", file=sys.stderr)
    return 2


def run(args: argparse.Namespace) -> int:
    try:
        params = load_params(args.params or default_params_path())
        mission = args.mission or params.mission.name
        key = m.key_no_fly(mission)
        if not 0.05 <= args.period <= 60.0:
            raise ValueError(f"--period {args.period:g} must be in [0.05, 60] s")
        if args.count is not None and args.count < 1:
            raise ValueError("--count must be at least 1")
        state = None if args.no_state else Path(args.state or default_state_path(args.file))
        zf = ZoneFile(args.file, parse_origin(args.origin), state=state)
        opts = options_from_args(args)
    except (ParamsError, NoFlyError, ValueError, ZenohConfigError) as exc:
        return _err(str(exc))
    stop = threading.Event()  # (Ctrl-C ends the loop)
    sent = 0
    if zf.note:
        print(f"relay-gcs no-fly: {zf.note}", file=sys.stderr, flush=True)
    print(f"zone set {zf.msg.seq} ({len(zf.msg.zones.zones)} zones): {zf.msg.zones.describe()}",
          flush=True)
    try:
        with open_session(opts) as session:
            pub = session.declare_publisher(key)
            if not args.quiet:
                print(f"publishing {args.file} on {key} every {args.period:g} s; Ctrl-C stops",
                      flush=True)
            while not stop.is_set():
                poll = zf.poll()
                if poll.error:
                    print(f"relay-gcs no-fly: {poll.error}", file=sys.stderr, flush=True)
                if poll.changed:
                    print(f"zone set {poll.msg.seq} ({len(poll.msg.zones.zones)} zones): "
                          f"{poll.msg.zones.describe()}", flush=True)
                pub.put(m.encode_no_fly(poll.msg))
                sent += 1
                if args.count is not None and sent >= args.count:
                    break
                stop.wait(args.period)
    except KeyboardInterrupt:
        print("relay-gcs no-fly: interrupted", file=sys.stderr)
        return 130
    if not args.quiet:
        print(f"done: {sent} publications, set {zf.msg.seq} in force", flush=True)
    return 0
