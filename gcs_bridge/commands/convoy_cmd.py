"""``relay-gcs convoy``: publish the convoy track on Zenoh from a route, a scenario case, a
live MAVLink position or NMEA.

Examples::

    relay-gcs convoy --route my_drive.csv --listen tcp/127.0.0.1:7447
    relay-gcs convoy --case case1 --time sim --connect tcp/127.0.0.1:7447
    relay-gcs convoy --mavlink udpin:127.0.0.1:14560 --sysid 3
    relay-gcs convoy --nmea udp:127.0.0.1:10110      # or --nmea serial:/dev/ttyUSB0:4800
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from typing import Any

from companion import messages as m
from companion.clock import Clock
from companion.frames import GeoOrigin
from companion.params import ParamsError, default_params_path, load_params
from companion.zenoh_session import (
    ZenohConfigError,
    add_zenoh_arguments,
    open_session,
    options_from_args,
)
from gcs_bridge.convoy import SimClockFollower, TrackConfig, WallClock, publish_loop
from gcs_bridge.routes import (
    DEFAULT_CONVOY_SPEED_M_S,
    MAX_CONVOY_SPEED_M_S,
    Route,
    RouteError,
    builtin_route,
    default_origin,
    load_route,
)
from gcs_bridge.sources.base import ConvoySource
from gcs_bridge.sources.route_player import RoutePlayer


def add_arguments(p: argparse.ArgumentParser) -> None:
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--route", metavar="FILE", help="route file: CSV t_s,x_m,y_m (or t_s,lat_deg,lon_deg) or GeoJSON LineString")
    src.add_argument("--case", metavar="NAME", help="the simulator scenario's route, e.g. case1 (gcs_bridge/data/routes/NAME.csv)")
    src.add_argument("--mavlink", metavar="CONN", help="convoy vehicle's MAVLink link (pymavlink string, e.g. udpin:127.0.0.1:14560)")
    src.add_argument("--nmea", metavar="SRC", help="NMEA GGA/RMC: udp:127.0.0.1:PORT or serial:/dev/ttyUSB0[:BAUD]")
    p.add_argument("--params", default=None, help="TOML parameters (mission name); default params/default.toml")
    p.add_argument("--mission", default=None, help="mission name (Zenoh prefix; default from params)")
    p.add_argument("--rate", type=float, default=2.0, help="messages per second (default 2)")
    p.add_argument("--time", choices=["wall", "sim"], default=None,
                   help="mission time base: wall (field) or sim (SITL, from the simulator clock key); default sim for --case, wall otherwise")
    p.add_argument("--start-s", type=float, default=None,
                   help="mission time of route time 0 (default: now for wall time, 0 for sim time)")
    p.add_argument("--speed", type=float, default=DEFAULT_CONVOY_SPEED_M_S, help="convoy speed (m/s) to play an untimed GeoJSON route")
    p.add_argument("--max-speed", type=float, default=MAX_CONVOY_SPEED_M_S, help="faster than this (m/s) is a bad jump")
    p.add_argument("--origin", default=None, metavar="LAT,LON[,ALT]", help="WGS84 origin of the local frame (default: the default map's)")
    p.add_argument("--sysid", type=int, default=None, help="MAVLink: only this system id")
    p.add_argument("--plan", default=None, metavar="FILE",
                   help="MAVLink/NMEA: the planned route (CSV/GeoJSON); the path ahead of the live position is published as the planned path")
    p.add_argument("--horizon", type=float, default=20.0, help="planned path this many seconds ahead (route sources)")
    p.add_argument("--recent", type=float, default=10.0, help="recent points over this many seconds")
    p.add_argument("--fix-timeout", type=float, default=2.0, help="no good fix this long: flag the track")
    p.add_argument("--hold", action="store_true", help="route/case: keep publishing the last point after the route ends")
    p.add_argument("--count", type=int, default=None, help="stop after this many messages")
    p.add_argument("--duration", type=float, default=None, help="stop after this many mission-time seconds")
    p.add_argument("--sim-wait", type=float, default=30.0, help="sim time: wait this long (wall s) for the first clock message")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    add_zenoh_arguments(p)


def _err(msg: str) -> int:
    print(f"relay-gcs convoy: error: {msg}", file=sys.stderr)
    return 2


def parse_origin(text: str | None) -> GeoOrigin:
    if text is None:
        return default_origin()
    try:
        vals = [float(v) for v in text.split(",")]
        if len(vals) not in (2, 3):
            raise ValueError
    except ValueError:
        raise ValueError(f"--origin {text!r} must be LAT,LON or LAT,LON,ALT") from None
    return GeoOrigin(*vals)


def _source(args: argparse.Namespace) -> ConvoySource | Route:
    """The live source, or the route to play (its start time is known only later)."""
    if args.plan and (args.route or args.case):
        raise ValueError("--plan is for live sources (--mavlink, --nmea); a route plans itself")
    if args.route:
        return load_route(args.route, speed_m_s=args.speed,
                          origin=parse_origin(args.origin) if args.origin else None,
                          max_speed_m_s=args.max_speed)
    if args.case:
        return builtin_route(args.case)
    plan = load_route(args.plan, speed_m_s=args.speed, origin=parse_origin(args.origin) if args.origin else None,
                      max_speed_m_s=args.max_speed) if args.plan else None
    live: ConvoySource
    if args.mavlink:
        from gcs_bridge.sources.mavlink import MavlinkSource

        live = MavlinkSource(args.mavlink, parse_origin(args.origin), sysid=args.sysid,
                             max_speed_m_s=args.max_speed)
    else:
        from gcs_bridge.sources.nmea import NmeaSource

        live = NmeaSource(args.nmea, parse_origin(args.origin), max_speed_m_s=args.max_speed)
    if plan is None:
        return live
    from gcs_bridge.sources.plan import PlannedSource

    return PlannedSource(live, plan)


def run(args: argparse.Namespace) -> int:
    try:
        params = load_params(args.params or default_params_path())
        mission = args.mission or params.mission.name
        m.key_track(mission)
        cfg = TrackConfig(rate_hz=args.rate, recent_s=args.recent, horizon_s=args.horizon,
                          fix_timeout_s=args.fix_timeout)
        if args.count is not None and args.count < 1:
            raise ValueError("--count must be at least 1")
        made = _source(args)
    except (ParamsError, RouteError, ValueError, OSError) as exc:
        return _err(str(exc))
    time_base = args.time or ("sim" if args.case else "wall")
    try:
        session_cm = open_session(options_from_args(args))
    except ZenohConfigError as exc:
        if not isinstance(made, Route):
            made.close()
        return _err(str(exc))
    with session_cm as session:
        follower: SimClockFollower | None = None
        clock: Clock
        if time_base == "sim":
            follower = SimClockFollower(session, mission)
            clock = follower.clock
            if not args.quiet:
                print(f"waiting for the simulator clock on {m.key_sim_clock(mission)} ...", flush=True)
            if not follower.received.wait(args.sim_wait):
                follower.close()
                if not isinstance(made, Route):
                    made.close()
                print(f"relay-gcs convoy: error: no simulator clock on {m.key_sim_clock(mission)} "
                      f"within {args.sim_wait:g} s (use --time wall outside SITL)", file=sys.stderr)
                return 1
        else:
            clock = WallClock()
        start_s = args.start_s if args.start_s is not None else (0.0 if time_base == "sim" else clock.now())
        source: ConvoySource
        if isinstance(made, Route):
            name = f"scenario:{args.case}" if args.case else ""
            source = RoutePlayer(made, start_s, name=name)
        else:
            source = made
        until = None
        if args.duration is not None:
            until = clock.now() + args.duration
        if isinstance(source, RoutePlayer) and not args.hold:
            end = source.end_s + 1.0 / args.rate
            until = end if until is None else min(until, end)
        last_print = [0.0]
        last_ok = [True]

        def progress(msg: m.ConvoyTrackMsg) -> None:
            changed = msg.fix_ok != last_ok[0]
            last_ok[0] = msg.fix_ok
            if args.quiet or (time.monotonic() - last_print[0] < 1.0 and not changed):
                return
            last_print[0] = time.monotonic()
            p = msg.recent[-1]
            counts = ", ".join(f"{k}={v}" for k, v in sorted(source.counters.items()))
            flag = "ok" if msg.fix_ok else "FLAGGED"
            print(f"track #{msg.seq} t={msg.stamp_s:.1f} convoy=({p.x_m:.1f}, {p.y_m:.1f}) "
                  f"fix {flag} planned={len(msg.planned)} [{counts}] {msg.source}", flush=True)

        if not args.quiet:
            print(f"publishing {source.name} on {m.key_track(mission)} at {args.rate:g} Hz "
                  f"({time_base} time); Ctrl-C stops", flush=True)
        stop = threading.Event()
        try:
            builder = publish_loop(session, source, clock, mission=mission, config=cfg, stop=stop,
                                   max_messages=args.count, until_s=until, on_message=progress)
        except KeyboardInterrupt:
            stop.set()
            print("relay-gcs convoy: interrupted", file=sys.stderr)
            return 130
        finally:
            source.close()
            if follower:
                follower.close()
        counts: dict[str, Any] = dict(source.counters)
        if not args.quiet:
            print(f"done: {builder.seq} messages; source counters {counts}", flush=True)
    return 0
