"""``relay-gcs monitor``: the live operator page on http://127.0.0.1:8765/ (offline, no CDN).

It listens to Zenoh only (convoy track, each companion's status and plan, the relay point,
liveliness) and never talks MAVLink to the UAVs: run it beside QGroundControl or Mission
Planner. Example::

    relay-gcs monitor --connect tcp/127.0.0.1:7447 --gcs 20,30,10
"""

from __future__ import annotations

import argparse
import sys
import threading
import time

from companion import messages as m
from companion.clock import MonotonicClock
from companion.no_fly import NoFlyError, load_no_fly
from companion.params import ParamsError, default_params_path, load_params
from companion.zenoh_session import (
    ZenohConfigError,
    add_zenoh_arguments,
    open_session,
    options_from_args,
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--port", type=int, default=8765, help="HTTP port (default 8765; 0 picks a free one)")
    p.add_argument("--host", default="127.0.0.1", help="HTTP bind address (default 127.0.0.1, this machine only)")
    p.add_argument("--map", default=None, help="map file (default: the embedded default map)")
    p.add_argument("--params", default=None, help="TOML parameters (mission, r_com_max); default params/default.toml")
    p.add_argument("--mission", default=None, help="mission name (default from params)")
    p.add_argument("--gcs", default=None, metavar="X,Y[,Z]",
                   help="GCS antenna position in the map's local metres, for the relay-chain indicator")
    p.add_argument("--no-fly", default=None, metavar="FILE",
                   help="no-fly zone file (the companions' --no-fly): drawn, and a UAV inside one "
                        "is flagged")
    p.add_argument("--stale", type=float, default=3.0, help="data older than this (s) is shown stale")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    add_zenoh_arguments(p)


def parse_xyz(text: str, what: str, default_z: float = 10.0) -> tuple[float, float, float]:
    try:
        v = [float(s) for s in text.split(",")]
        if len(v) not in (2, 3) or not all(map(lambda x: x == x and abs(x) < 1e7, v)):
            raise ValueError
    except ValueError:
        raise ValueError(f"{what} {text!r} must be X,Y or X,Y,Z (metres, local frame)") from None
    return (v[0], v[1], v[2] if len(v) == 3 else default_z)


def _err(msg: str) -> int:
    print(f"relay-gcs monitor: error: {msg}", file=sys.stderr)
    return 2


def run(args: argparse.Namespace) -> int:
    from gcs_bridge.monitor.server import MonitorServer, ZenohFeed, map_json
    from gcs_bridge.monitor.state import MonitorState, exact_link
    from gcs_bridge.urban import MapError, load_default_map, load_map

    try:
        params = load_params(args.params or default_params_path())
        mission = args.mission or params.mission.name
        m.key_track(mission)
        gcs = parse_xyz(args.gcs, "--gcs") if args.gcs else None
        if not args.stale > 0:
            raise ValueError("--stale must be positive")
        umap = load_map(args.map) if args.map else load_default_map()
        zones = load_no_fly(args.no_fly, umap.origin) if args.no_fly else None
    except (ParamsError, MapError, NoFlyError, ValueError) as exc:
        return _err(str(exc))
    try:
        link = exact_link(umap, params.feasible.r_com_max_m)
        note = ""
    except ImportError as exc:  # pragma: no cover - feasible ships with the ground install
        link, note = None, f"LOS model unavailable ({exc})"
    state = MonitorState(MonotonicClock(), stale_s=args.stale, gcs_xyz=gcs,
                         convoy_antenna_m=params.feasible.convoy_antenna_height_m, link=link,
                         link_note=note, r_com_max_m=params.feasible.r_com_max_m,
                         no_fly=zones)
    try:
        session_cm = open_session(options_from_args(args))
    except ZenohConfigError as exc:
        return _err(str(exc))
    try:
        server = MonitorServer(state, map_json(umap), host=args.host, port=args.port,
                               title=f"convoy-relay monitor: {mission}")
    except OSError as exc:
        return _err(f"cannot serve on {args.host}:{args.port} ({exc.strerror or exc})")
    with session_cm as session, server:
        feed = ZenohFeed(session, mission, state)
        print(f"operator monitor for mission {mission!r} on {server.url} "
              f"({umap.n_buildings} buildings); Ctrl-C stops", flush=True)
        stop = threading.Event()
        t_end = None if args.duration is None else time.monotonic() + args.duration
        try:
            while not stop.wait(0.2):
                if t_end is not None and time.monotonic() > t_end:
                    break
        except KeyboardInterrupt:
            print("relay-gcs monitor: interrupted", file=sys.stderr)
        finally:
            feed.close()
    return 0
