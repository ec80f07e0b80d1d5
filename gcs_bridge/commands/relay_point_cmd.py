"""``relay-gcs relay-point``: where the intermediate relay UAV should loiter for a GCS and a
convoy route, and how often the whole chain is then connected; optionally publish it.

Examples::

    relay-gcs relay-point --gcs 20,30,10 --case case1
    relay-gcs relay-point --gcs 20,30,10 --route drive.csv --out relay.json \\
        --publish --connect tcp/127.0.0.1:7447
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path

import numpy as np

from companion.no_fly import load_no_fly
from companion.params import ParamsError, default_params_path, load_params
from companion.zenoh_session import (
    ZenohConfigError,
    add_zenoh_arguments,
    open_session,
    options_from_args,
)
from gcs_bridge.commands.monitor_cmd import parse_xyz
from gcs_bridge.relay_point import (
    RelayPoint,
    RelayPointError,
    RelaySearch,
    chain_connectivity,
    encode_relay_point,
    find_relay_point,
    follower_orbits,
    key_relay_point,
)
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
        for name in ("step", "grid", "height_step"):
            if not getattr(args, name) > 0:
                raise ValueError(f"--{name.replace('_', '-')} must be positive")
        umap = load_map(args.map) if args.map else load_default_map()
        zones = load_no_fly(args.no_fly, umap.origin).zones if args.no_fly else ()
        mission = args.mission or params.mission.name
        key = key_relay_point(mission)
    except (ParamsError, RouteError, MapError, ValueError) as exc:  # (NoFlyError too)
        return _err(str(exc))
    t0 = time.monotonic()
    print(f"route {route.name}: {route.duration_s:.0f} s, {route.length_m:.0f} m; GCS at "
          f"({gcs[0]:.0f}, {gcs[1]:.0f}, {gcs[2]:.0f}); computing the followers' orbits ...", flush=True)
    orbits = follower_orbits(umap, route, params, args.step)
    print(f"  {int(orbits.ok.sum())}/{len(orbits.ok)} samples have a feasible orbit; searching ...", flush=True)
    search = RelaySearch(grid_step_m=args.grid, height_step_m=args.height_step, radius_m=args.radius)
    try:
        rp = find_relay_point(umap, gcs, orbits, params, search, route_name=route.name,
                              no_fly=zones)
    except RelayPointError as exc:
        print(f"relay-gcs relay-point: no relay point: {exc}", file=sys.stderr)
        return 1
    if umap.origin is not None:
        lat, lon, alt = umap.origin.to_geodetic(np.array([rp.x_m, rp.y_m, rp.height_m]))
        rp = RelayPoint(rp.x_m, rp.y_m, rp.height_m, rp.radius_m, rp.coverage, rp.gcs_xyz, rp.route,
                        float(lat), float(lon), float(alt))
    print(f"relay loiter point: ({rp.x_m:.0f}, {rp.y_m:.0f}) m at {rp.height_m:.0f} m, radius "
          f"{rp.radius_m:.0f} m; GCS-relay-follower links hold for {100 * rp.coverage:.1f}% of "
          f"(time, phase) samples [{time.monotonic() - t0:.1f} s]")
    if rp.lat_deg is not None:
        print(f"  WGS84 {rp.lat_deg:.7f}, {rp.lon_deg:.7f}, {rp.alt_amsl_m:.1f} m AMSL "
              f"(MAV_CMD_DO_REPOSITION / a loiter waypoint with radius {rp.radius_m:.0f} m)")
    doc: dict[str, object] = {"relay_point": rp.as_dict()}
    if not args.no_chain:
        stats = chain_connectivity(umap, gcs, orbits, params, rp)
        doc["chain"] = stats.as_dict()
        print(f"whole chain GCS-...-convoy connected (ideal flight, {stats.samples} samples): "
              f"with this relay {100 * stats.connected_with_relay:.1f}%, with the paper's midpoint "
              f"relay {100 * stats.connected_midpoint_relay:.1f}%, without a relay "
              f"{100 * stats.connected_direct:.1f}% (followers see the convoy "
              f"{100 * stats.followers_see_convoy:.1f}%)")
    if args.out:
        Path(args.out).write_text(json.dumps(doc, indent=2) + "\n")
        print(f"wrote {args.out}")
    if args.publish:
        return _publish(args, key, rp)
    return 0


def _publish(args: argparse.Namespace, key: str, rp: RelayPoint) -> int:
    payload = encode_relay_point(rp)
    try:
        session_cm = open_session(options_from_args(args))
    except ZenohConfigError as exc:
        return _err(str(exc))
    with session_cm as session:
        qbl = session.declare_queryable(key, lambda q: q.reply(key, payload))
        print(f"publishing on {key} every {args.period:g} s; Ctrl-C stops", flush=True)
        stop = threading.Event()
        sent = 0
        try:
            while not stop.is_set():
                session.put(key, payload)
                sent += 1
                if args.count is not None and sent >= args.count:
                    break
                stop.wait(args.period)
        except KeyboardInterrupt:
            print("relay-gcs relay-point: interrupted", file=sys.stderr)
        finally:
            qbl.undeclare()  # type: ignore[no-untyped-call]
    return 0
