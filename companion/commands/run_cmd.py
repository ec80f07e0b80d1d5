"""``relay-companion run``: the flight program.

Validates every input (params, table, MAVLink connection, ids, Zenoh config, origin, no-fly
zones, log paths) before it touches a link, then: opens MAVLink (own heartbeat, comp 191) and Zenoh,
waits for the autopilot, and runs the 2 Hz loop until SIGINT/SIGTERM, ``--duration`` or
``--max-ticks``. Exit codes: 0 done, 2 bad input, 3 no autopilot within ``--wait-autopilot``,
4 a link could not be opened (busy port, missing serial device, Zenoh endpoint in use).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any, TextIO

from companion import messages as m
from companion.adapters import make_adapter
from companion.adapters.ardupilot import CLIMBS, TURNS
from companion.adapters.px4 import METHODS
from companion.cliutil import env_flag
from companion.clock import Clock, ExternalClock, MonotonicClock
from companion.frames import GeoOrigin, origin_of_table_meta
from companion.guidance import Guidance
from companion.loop import Companion
from companion.lvfg import Lvfg
from companion.mavlink_link import LinkConfigError, MavlinkLink, parse_connection
from companion.no_fly import MAX_ZONES, NoFlyError, NoFlyZones, check_guidance, load_no_fly
from companion.orbit_table import OrbitTable, TableError
from companion.params import ParamsError, default_params_path, load_params
from companion.signing import SigningError, load_signing
from companion.watchdog import Watchdog
from companion.zenoh_link import ZenohLink
from companion.zenoh_session import (
    ZenohConfigError,
    add_zenoh_arguments,
    build_config,
    options_from_args,
)

log = logging.getLogger("companion.run")


class InputError(ValueError):
    pass


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--params", default=None, help="TOML parameter file (default: params/default.toml)")
    p.add_argument("--table", required=True, help="orbit table file (from relay-gcs tables)")
    p.add_argument("--expected-map-hash", default=None,
                   help="refuse a table not built for this map hash")
    p.add_argument("--mavlink", required=True, metavar="CONN",
                   help="autopilot link: udpin:H:P, udpout:H:P, tcp:H:P, tcpin:H:P, "
                        "/dev/ttyX,BAUD (MAVSDK spellings udpin://H:P etc. accepted)")
    p.add_argument("--target-system", type=int, default=None,
                   help="autopilot system id (default: the first autopilot heard)")
    p.add_argument("--uav-id", required=True, help="this UAV's id (a Zenoh key chunk)")
    p.add_argument("--pair-id", default=None, help="the pair UAV's id (omit to fly alone)")
    add_zenoh_arguments(p)
    p.add_argument("--orbits", default="table", choices=["table", "exact"],
                   help="orbit source; only 'table' runs on the board ('exact' needs the "
                        "ground-side geometry)")
    p.add_argument("--origin", default=None, metavar="LAT,LON[,ALT]",
                   help="WGS84 origin of the map's local frame (default: from the table)")
    p.add_argument("--clock", default="monotonic", choices=["monotonic", "telemetry"],
                   help="monotonic in flight; telemetry (autopilot boot time) in SITL")
    p.add_argument("--guidance", default="nmpc", choices=["nmpc", "lvfg"],
                   help="guidance law (LVFG also flies the approach and every fallback)")
    p.add_argument("--nmpc-suboptimal", default="accept", choices=["accept", "lvfg"],
                   help="an NMPC iterate stopped at max_iter: fly it, or fly LVFG that tick")
    p.add_argument("--ardupilot-turn", default="roll", choices=list(TURNS),
                   help="roll override (default, measured best) or GUIDED_CHANGE_HEADING")
    p.add_argument("--ardupilot-climb", default="altitude", choices=list(CLIMBS),
                   help="GUIDED_CHANGE_ALTITUDE target (default) or pitch override")
    p.add_argument("--px4-method", default="attitude", choices=list(METHODS),
                   help="attitude+thrust with own speed loop (default) or position+velocity")
    p.add_argument("--px4-stream-hz", type=float, default=10.0,
                   help="PX4 offboard setpoint rate between solves (default 10)")
    p.add_argument("--log", default=None, metavar="PATH",
                   help="per-tick JSON lines ('-' = stdout; default: none)")
    p.add_argument("--tlog", default=None, metavar="PATH", help="also write a MAVLink .tlog")
    p.add_argument("--signing-key", default=None, metavar="FILE",
                   help="MAVLink2 signing key file (mode 0600: 64 hex digits, 32 raw bytes or a "
                        "MAVProxy passphrase); signs everything sent, refuses unsigned traffic")
    p.add_argument("--signing-allow-unsigned", action="store_true",
                   help="with --signing-key: still accept unsigned incoming messages")
    p.add_argument("--wait-autopilot", type=float, default=0.0, metavar="S",
                   help="give up (exit 3) without an autopilot after S wall seconds (0: never)")
    p.add_argument("--no-fly", default=os.environ.get("RELAY_NO_FLY") or None, metavar="FILE",
                   help="no-fly zones (TOML, [[zone]] tables; docs/deployment.md) the NMPC keeps "
                        "its plan out of ($RELAY_NO_FLY)")
    p.add_argument("--gcs-no-fly", action="store_const", const="1",
                   default=os.environ.get("RELAY_GCS_NO_FLY", ""),
                   help="also fly the no-fly zone sets the GCS publishes (relay-gcs no-fly), on "
                        f"top of --no-fly; the NMPC is then built with {MAX_ZONES} zone slots "
                        "($RELAY_GCS_NO_FLY=1)")
    p.add_argument("--duration", type=float, default=0.0, metavar="S",
                   help="stop after S seconds on the loop's clock (0: run until signalled)")
    p.add_argument("--max-ticks", type=int, default=0, help="stop after N ticks (0: no limit)")
    p.add_argument("-v", "--verbose", action="store_true")


def _origin(text: str | None, table: OrbitTable) -> GeoOrigin:
    if text is None:
        try:
            origin = origin_of_table_meta(table.header.get("meta", {}))
        except ValueError as exc:
            raise InputError(f"{table.path}: {exc}") from None
        if origin is None:
            raise InputError(f"{table.path}: the table carries no map origin; give --origin "
                             "LAT,LON[,ALT] (the map's WGS84 origin)")
        return origin
    parts = text.split(",")
    try:
        vals = [float(v) for v in parts]
    except ValueError:
        raise InputError(f"--origin {text!r}: expected LAT,LON[,ALT] numbers") from None
    if len(vals) not in (2, 3):
        raise InputError(f"--origin {text!r}: expected LAT,LON[,ALT]")
    try:
        return GeoOrigin(*vals)
    except ValueError as exc:
        raise InputError(f"--origin {text!r}: {exc}") from None


def _check(args: argparse.Namespace) -> dict[str, Any]:
    """Everything validated, nothing opened but the table (read-only)."""
    try:
        args.gcs_no_fly = env_flag("RELAY_GCS_NO_FLY", args.gcs_no_fly)
    except ValueError as exc:
        raise InputError(str(exc)) from None
    try:
        params = load_params(args.params or default_params_path())
    except ParamsError as exc:
        raise InputError(str(exc)) from None
    if args.orbits == "exact":
        raise InputError("--orbits exact is not available on the board (it needs the ground-"
                         "side geometry, gcs_bridge); build a table with relay-gcs and pass it")
    for what, ident in (("--uav-id", args.uav_id), ("--pair-id", args.pair_id)):
        if ident is not None:
            try:
                m.key_plan(params.mission.name, ident)
            except ValueError as exc:
                raise InputError(f"{what}: {exc}") from None
    if args.pair_id is not None and args.pair_id == args.uav_id:
        raise InputError(f"--pair-id {args.pair_id!r} is this UAV's own id")
    try:
        spec = parse_connection(args.mavlink)
    except LinkConfigError as exc:
        raise InputError(str(exc)) from None
    if args.target_system is not None and not 1 <= args.target_system <= 255:
        raise InputError(f"--target-system {args.target_system} not in 1..255")
    if not 2.5 < args.px4_stream_hz <= 50:
        raise InputError(f"--px4-stream-hz {args.px4_stream_hz} must be in (2.5, 50]")
    zopts = options_from_args(args)
    try:
        build_config(zopts)
    except ZenohConfigError as exc:
        raise InputError(str(exc)) from None
    for what, path in (("--log", args.log), ("--tlog", args.tlog)):
        if path and path != "-" and not Path(path).resolve().parent.is_dir():
            raise InputError(f"{what} {path}: its folder does not exist")
    if args.duration < 0 or args.max_ticks < 0 or args.wait_autopilot < 0:
        raise InputError("--duration, --max-ticks and --wait-autopilot must be >= 0")
    signing = None
    if getattr(args, "signing_key", None):
        try:
            signing = load_signing(args.signing_key,
                                   require_signed=not args.signing_allow_unsigned)
        except SigningError as exc:
            raise InputError(str(exc)) from None
    try:
        table = OrbitTable.load(args.table, expected_map_hash=args.expected_map_hash)
    except TableError as exc:
        raise InputError(str(exc)) from None
    try:
        origin = _origin(args.origin, table)
        zones = _zones(args, origin)
    except InputError:
        table.close()
        raise
    return {"params": params, "spec": spec, "zopts": zopts, "table": table, "origin": origin,
            "signing": signing, "no_fly": zones}


def zone_slots(args: argparse.Namespace, zones: NoFlyZones) -> int:
    """The NMPC's zone slots: exactly the file's zones (each costs solve time,
    docs/benchmarks.md), or MAX_ZONES with --gcs-no-fly (sets arrive in flight)."""
    return MAX_ZONES if getattr(args, "gcs_no_fly", False) else len(zones.zones)


def _zones(args: argparse.Namespace, origin: GeoOrigin) -> NoFlyZones:
    if getattr(args, "gcs_no_fly", False) and args.guidance != "nmpc":
        raise InputError(f"--gcs-no-fly needs --guidance nmpc: --guidance {args.guidance} only "
                         "turns away from no-fly zones (no look-ahead)")
    if not args.no_fly:
        return NoFlyZones("", (), ())
    try:
        zones = load_no_fly(args.no_fly, origin)
        check_guidance(zones, args.guidance)
    except NoFlyError as exc:
        raise InputError(f"--no-fly {exc}") from None
    return zones


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, stream=sys.stderr,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        cfg = _check(args)
    except InputError as exc:
        print(f"relay-companion run: {exc}", file=sys.stderr)
        return 2
    params, table = cfg["params"], cfg["table"]
    telemetry = args.clock == "telemetry"
    clock: Clock
    if telemetry:
        ext = ExternalClock(wall_timeout_s=params.companion.mavlink_timeout_s)
        clock, offset = ext, 0.0
    else:
        ext = None
        clock, offset = MonotonicClock(), time.time() - time.monotonic()
    guidance: Guidance
    if args.guidance == "nmpc":
        from companion.nmpc import Nmpc  # CasADi build: only when asked for

        guidance = Nmpc(params, max_no_fly=zone_slots(args, cfg["no_fly"]))
    else:
        guidance = Lvfg(params)
    stop = threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:
        log.info("signal %d: stopping", signum)
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_signal)
    log_out: TextIO | None = None
    with contextlib.ExitStack() as stack:
        stack.callback(table.close)
        if args.log == "-":
            log_out = sys.stdout
        elif args.log:
            log_out = stack.enter_context(Path(args.log).open("a", encoding="utf-8"))
        wd = stack.enter_context(Watchdog.from_environ())
        try:
            link = stack.enter_context(MavlinkLink(
                cfg["spec"], clock=clock, origin=cfg["origin"],
                timeout_s=params.companion.mavlink_timeout_s, target_system=args.target_system,
                tlog_path=args.tlog, on_time=ext.set if ext is not None else None,
                use_telemetry_time=telemetry, signing=cfg["signing"],
            ))
        except OSError as exc:  # port busy, serial device missing
            print(f"relay-companion run: cannot open MAVLink {cfg['spec']}: {exc}",
                  file=sys.stderr)
            return 4
        link.start()
        log.info("MAVLink %s open; waiting for the autopilot", cfg["spec"])
        t_wait = time.monotonic()
        while not stop.is_set() and not (link.autopilot and not link.silent()):
            if args.wait_autopilot and time.monotonic() - t_wait > args.wait_autopilot:
                print(f"relay-companion run: no autopilot on {cfg['spec']} within "
                      f"{args.wait_autopilot:g} s", file=sys.stderr)
                return 3
            stop.wait(0.1)
        if stop.is_set():
            return 0
        log.info("autopilot: %s (system %s)", link.autopilot, link.decoder.target_system)
        try:
            zl = stack.enter_context(ZenohLink(cfg["zopts"], mission=params.mission.name,
                                               uav_id=args.uav_id, pair_id=args.pair_id,
                                               now=lambda: clock.now() + offset,
                                               gcs_no_fly=args.gcs_no_fly))
        except Exception as exc:  # zenoh raises its own error type (e.g. a busy --listen)
            print(f"relay-companion run: cannot open Zenoh: {exc}", file=sys.stderr)
            return 4

        def factory(kind: str) -> Any:
            return make_adapter(kind, link, params, cfg["origin"],
                                ardupilot_turn=args.ardupilot_turn,
                                ardupilot_climb=args.ardupilot_climb,
                                px4_method=args.px4_method, px4_stream_hz=args.px4_stream_hz)

        comp = Companion(
            params, uav_id=args.uav_id, orbits=table, guidance=guidance, fallback=Lvfg(params),
            link=link, make_adapter=factory, clock=clock, bus=zl, mission_offset_s=offset,
            log_file=log_out, stream_hz=args.px4_stream_hz, cost_timer=time.perf_counter,
            expect_pair=args.pair_id is not None,
            accept_suboptimal=args.nmpc_suboptimal == "accept",
            no_fly=cfg["no_fly"],
            gcs_no_fly=args.gcs_no_fly,
            on_tick=lambda d: wd.tick(f"{args.uav_id}: {d.text}"),
        )
        t_end = clock.now() + args.duration if args.duration else None
        if t_end is not None:
            def stop_at_end() -> None:
                while not stop.is_set():
                    if clock.now() >= t_end:
                        stop.set()
                    stop.wait(0.05)

            threading.Thread(target=stop_at_end, daemon=True).start()
        wd.ready(f"{args.uav_id}: flying with {link.autopilot}")
        log.info("loop running (%s clock, %s guidance)", args.clock, guidance.name)
        if cfg["no_fly"].zones or args.gcs_no_fly:
            log.info("no-fly zones from %s (%d NMPC zone slots): %s%s", cfg["no_fly"].path or "no file",
                     getattr(guidance, "zone_slots", 0), cfg["no_fly"].describe(),
                     "; and the GCS's sets (--gcs-no-fly)" if args.gcs_no_fly else "")
        comp.run(stop, max_ticks=args.max_ticks or None)
        wd.stopping()
        summary = {"uav_id": args.uav_id, "state": comp.supervisor.state.value,
                   "counters": comp.counters.flat(), "mavlink": link.counters,
                   "zenoh": zl.counters_copy(), "transitions": comp.supervisor.transitions}
        print(json.dumps(summary), file=sys.stderr)
        with contextlib.suppress(Exception):
            link.statustext(4, f"relay {args.uav_id}: companion stopped")
    return 0
