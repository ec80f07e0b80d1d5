"""``relay-gcs relay-point``: where the intermediate relay UAV should loiter for a GCS and a
convoy route, and how often the whole chain is then connected; optionally publish it.

Examples::

    relay-gcs relay-point --gcs 20,30,10 --case case1
    relay-gcs relay-point --gcs 20,30,10 --route drive.csv --out relay.json \\
        --publish --connect tcp/127.0.0.1:7447
    relay-gcs relay-point --gcs 20,30,10 --case case1 --publish --gcs-no-fly \\
        --connect tcp/127.0.0.1:7447      # moves the circle off zones the GCS adds
"""

from __future__ import annotations

import argparse
import sys
import time

from companion.no_fly import NoFlyZones, load_no_fly
from companion.params import ParamsError, default_params_path, load_params
from companion.zenoh_session import (
    ZenohConfigError,
    add_zenoh_arguments,
    open_session,
    options_from_args,
)
from gcs_bridge.commands.monitor_cmd import parse_xyz
from gcs_bridge.relay_point import RelayPointError, RelaySearch, follower_orbits, key_relay_point
from gcs_bridge.relay_publish import RelayPublisher, Search, write_out
from gcs_bridge.routes import DEFAULT_CONVOY_SPEED_M_S, RouteError, builtin_route, load_route


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--gcs", required=True, metavar="X,Y[,Z]", help="GCS antenna, local metres (Z default 10 m)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--route", metavar="FILE", help="convoy route file (CSV or GeoJSON)")
    src.add_argument("--case", metavar="NAME", help="built-in route, e.g. case1")
    p.add_argument("--speed", type=float, default=DEFAULT_CONVOY_SPEED_M_S, help="speed (m/s) for an untimed GeoJSON route")
    p.add_argument("--map", default=None, help="map file (default: the embedded default map)")
    p.add_argument("--params", default=None, help="TOML parameters (default params/default.toml)")
    p.add_argument("--mission", default=None, help="mission name for --publish (default from params)")
    p.add_argument("--step", type=float, default=1.0, help="route sample step (s)")
    p.add_argument("--grid", type=float, default=25.0, help="candidate grid step (m)")
    p.add_argument("--height-step", type=float, default=15.0, help="candidate height step (m)")
    p.add_argument("--radius", type=float, default=None, help="relay loiter radius (m; default orbit r_d)")
    p.add_argument("--no-fly", default=None, metavar="FILE",
                   help="no-fly zone file (the companions' --no-fly): the loiter circle keeps "
                        "clear of every zone, grown by companion.no_fly_margin_m")
    p.add_argument("--no-chain", action="store_true", help="skip the chain-connectivity figure")
    p.add_argument("--out", default=None, help="write the relay point (and figures) as JSON here")
    p.add_argument("--publish", action="store_true", help="publish it on Zenoh <mission>/relay/point (1 Hz, also answers queries)")
    p.add_argument("--count", type=int, default=None, help="with --publish: stop after this many messages")
    p.add_argument("--period", type=float, default=1.0, help="with --publish: seconds between messages")
    p.add_argument("--gcs-no-fly", action="store_true",
                   help="with --publish: take the GCS's zone sets (relay-gcs no-fly) on top of "
                        "--no-fly, and move the loiter circle when a set puts a zone on it")
    add_zenoh_arguments(p)


def _err(msg: str) -> int:
    print(f"relay-gcs relay-point: error: {msg}", file=sys.stderr)
    return 2


def run(args: argparse.Namespace) -> int:
    from gcs_bridge.urban import MapError, load_default_map, load_map

    try:
        params = load_params(args.params or default_params_path())
        gcs = parse_xyz(args.gcs, "--gcs")
        route = load_route(args.route, speed_m_s=args.speed) if args.route else builtin_route(args.case)
        for name in ("step", "grid", "height_step", "period"):
            if not getattr(args, name) > 0:
                raise ValueError(f"--{name.replace('_', '-')} must be positive")
        if args.gcs_no_fly and not args.publish:
            raise ValueError("--gcs-no-fly needs --publish (it follows the sets while publishing)")
        umap = load_map(args.map) if args.map else load_default_map()
        board = (load_no_fly(args.no_fly, umap.origin) if args.no_fly
                 else NoFlyZones("", (), ()))
        mission = args.mission or params.mission.name
        key = key_relay_point(mission)
    except (ParamsError, RouteError, MapError, ValueError) as exc:  # (NoFlyError too)
        return _err(str(exc))
    t0 = time.monotonic()
    print(f"route {route.name}: {route.duration_s:.0f} s, {route.length_m:.0f} m; GCS at "
          f"({gcs[0]:.0f}, {gcs[1]:.0f}, {gcs[2]:.0f}); computing the followers' orbits ...", flush=True)
    orbits = follower_orbits(umap, route, params, args.step)
    print(f"  {int(orbits.ok.sum())}/{len(orbits.ok)} samples have a feasible orbit; searching ...", flush=True)
    search = Search(umap, gcs, orbits, params,
                    RelaySearch(grid_step_m=args.grid, height_step_m=args.height_step,
                                radius_m=args.radius), route.name, chain=not args.no_chain)
    try:
        found = search.locate(board.zones)
    except RelayPointError as exc:
        print(f"relay-gcs relay-point: no relay point: {exc}", file=sys.stderr)
        return 1
    rp = found.point
    print(f"relay loiter point: {found.describe()} [{time.monotonic() - t0:.1f} s]")
    if rp.lat_deg is not None:
        print(f"  WGS84 {rp.lat_deg:.7f}, {rp.lon_deg:.7f}, {rp.alt_amsl_m:.1f} m AMSL "
              f"(MAV_CMD_DO_REPOSITION / a loiter waypoint with radius {rp.radius_m:.0f} m)")
    if found.chain is not None:
        stats = found.chain
        print(f"whole chain GCS-...-convoy connected (ideal flight, {stats.samples} samples): "
              f"with this relay {100 * stats.connected_with_relay:.1f}%, with the paper's midpoint "
              f"relay {100 * stats.connected_midpoint_relay:.1f}%, without a relay "
              f"{100 * stats.connected_direct:.1f}% (followers see the convoy "
              f"{100 * stats.followers_see_convoy:.1f}%)")
    if args.out:
        write_out(args.out, found)
        print(f"wrote {args.out}")
    if args.publish:
        try:
            session_cm = open_session(options_from_args(args))
        except ZenohConfigError as exc:
            return _err(str(exc))
        pub = RelayPublisher(key, mission, found, search, board, args.out,
                             follow_gcs=args.gcs_no_fly)
        with session_cm as session:
            pub.run(session, period_s=args.period, count=args.count)
    return 0
