"""``relay-sim vehicle``: run emulated vehicles (JSBSim + autopilot emulator) as MAVLink peers.

Example: ``relay-sim vehicle --personality ardupilot --instance 0`` listens on UDP
127.0.0.1:14550 (udpin: replies to whoever sent last) and TCP 127.0.0.1:5760, system id 1.
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import threading
import time

from companion.signing import load_key_file
from companion.zenoh_session import ZenohConfigError, add_zenoh_arguments, options_from_args
from sim.autopilot.core import DEFAULT_HOME, VehicleConfig, VehicleConfigError
from sim.fdm import FdmError, Gust, Wind
from sim.mavlink_endpoint import EndpointError


def _speedup(text: str) -> float | None:
    if text in ("max", "afap", "0"):
        return None
    try:
        k = float(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"--speedup {text!r}: a number or 'max'") from exc
    if not (math.isfinite(k) and 0.01 <= k <= 10000):
        raise argparse.ArgumentTypeError(f"--speedup {text!r} must be in 0.01..10000 or 'max'")
    return k


def _wind(text: str) -> Wind:
    try:
        return Wind.parse(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from exc


def _gust(text: str) -> Gust:
    try:
        return Gust.parse(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from exc


def _home(text: str) -> tuple[float, float, float]:
    try:
        parts = [float(p) for p in text.split(",")]
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"--home {text!r}: LAT,LON[,ALT_M]") from exc
    if len(parts) not in (2, 3):
        raise argparse.ArgumentTypeError(f"--home {text!r}: LAT,LON[,ALT_M]")
    return (parts[0], parts[1], parts[2] if len(parts) == 3 else 0.0)


def _param(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    if not sep or not name.strip():
        raise argparse.ArgumentTypeError(f"--param {text!r}: NAME=VALUE")
    try:
        return name.strip().upper(), float(value)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"--param {text!r}: VALUE must be a number") from exc


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--personality", choices=["ardupilot", "px4"], default="ardupilot")
    p.add_argument("--instance", type=int, default=0,
                   help="instance I: UDP 14550+10I, TCP 5760+10I, system id I+1 (default 0)")
    p.add_argument("--count", type=int, default=1,
                   help="run this many vehicles (instances I..I+N-1) in one world")
    p.add_argument("--udp-port", type=int, default=None, help="override the UDP port (one vehicle)")
    p.add_argument("--tcp-port", type=int, default=None,
                   help="override the TCP port (one vehicle; -1 = no TCP server)")
    p.add_argument("--speedup", type=_speedup, default=1.0,
                   help="K x real time, or 'max' for as fast as possible (default 1)")
    p.add_argument("--wind", type=_wind, default=Wind(),
                   help="SPEED[,FROM_DEG[,none|light|moderate|severe]], e.g. 5,270,light")
    p.add_argument("--gust", type=_gust, action="append", default=[],
                   help="AT_S,SPEED[,FROM_DEG]: a (1-cos) gust at that sim time (repeatable)")
    p.add_argument("--seed", type=int, default=0,
                   help="random seed of the turbulence (vehicle k uses SEED + k)")
    p.add_argument("--home", type=_home, default=DEFAULT_HOME, help="LAT,LON[,GROUND_ALT_M]")
    p.add_argument("--boot-delay", type=float, default=20.0,
                   help="arming refused this many sim seconds after boot (default 20, as "
                        "real ArduPlane)")
    p.add_argument("--boot-mode-reset", type=float, default=0.0,
                   help="ArduPlane quirk: a mode set before this many seconds after boot is "
                        "replaced by MANUAL then (default 0: off)")
    p.add_argument("--start", choices=["ground", "air"], default="ground",
                   help="'air' starts armed and flying in GUIDED (ArduPlane) / AUTO.LOITER (PX4)")
    p.add_argument("--start-alt", type=float, default=100.0, help="air start height above home")
    p.add_argument("--param", type=_param, action="append", default=[],
                   help="autopilot parameter NAME=VALUE (repeatable), e.g. GUIDED_TIMEOUT=3")
    p.add_argument("--duration", type=float, default=None,
                   help="stop after this many simulated seconds (default: run until Ctrl-C)")
    p.add_argument("--mission", default="demo", help="Zenoh mission name for the sim clock")
    p.add_argument("--quiet", action="store_true", help="no periodic status lines")
    p.add_argument("--signing-key", default=None, metavar="FILE",
                   help="MAVLink2 signing key file (mode 0600; see docs/security.md): sign "
                        "everything, refuse unsigned or wrongly signed messages")
    add_zenoh_arguments(p)


def _sigterm(_signum: int, _frame: object) -> None:
    raise KeyboardInterrupt  # leave through the with-block: sockets and Zenoh closed


def run(args: argparse.Namespace) -> int:
    from sim.world import World

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _sigterm)

    if args.count < 1 or args.count > 20:
        print("relay-sim vehicle: --count must be 1..20", file=sys.stderr)
        return 2
    if args.count > 1 and (args.udp_port is not None or args.tcp_port is not None):
        print("relay-sim vehicle: --udp-port/--tcp-port need --count 1", file=sys.stderr)
        return 2
    try:
        cfgs = [VehicleConfig(
            personality=args.personality, instance=args.instance + k,
            udp_port=args.udp_port, tcp_port=args.tcp_port, home=args.home,
            boot_delay_s=args.boot_delay, boot_mode_reset_s=args.boot_mode_reset,
            start=args.start, start_alt_m=args.start_alt,
            start_offset_ne_m=(0.0, 150.0 * k), wind=args.wind, gusts=tuple(args.gust), seed=args.seed + k, params=dict(args.param))
            for k in range(args.count)]
        zopts = options_from_args(args) if (args.connect or args.listen or args.zenoh_config) \
            else None
        key = load_key_file(args.signing_key) if args.signing_key else None
        world = World(cfgs, speedup=args.speedup, zenoh_options=zopts, mission=args.mission,
                      signing_key=key)
    except (VehicleConfigError, FdmError, EndpointError, ZenohConfigError, ValueError) as exc:
        print(f"relay-sim vehicle: {exc}", file=sys.stderr)
        return 2
    with world:
        pace = "as fast as possible" if args.speedup is None else f"{args.speedup:g}x real time"
        for sv in world.vehicles:
            c = sv.vehicle.cfg
            udp = f"udpin 127.0.0.1:{sv.udp_port}" if sv.udp_port else "no UDP"
            tcp = f"tcp 127.0.0.1:{sv.tcp_port}" if sv.tcp_port else "no TCP"
            print(f"vehicle sysid {sv.sysid} ({c.personality}): {udp}  {tcp}  boot delay "
                  f"{c.boot_delay_s:g} s", flush=True)
        print(f"world running {pace}; Ctrl-C to stop", flush=True)
        wall0 = time.monotonic()
        next_report = 10.0
        while args.duration is None or world.t_s < args.duration:
            world.run_for(1.0)
            if not args.quiet and world.t_s >= next_report:
                next_report += 10.0
                parts = []
                for sv in world.vehicles:
                    v = sv.vehicle
                    st = v.state()
                    parts.append(f"#{sv.sysid} {v.p.mode_name(v.mode)}"
                                 f"{' armed' if v.armed else ''} h={st.alt_agl_m:.0f}m"
                                 f" v={st.airspeed_m_s:.1f}m/s")
                rate = world.t_s / max(time.monotonic() - wall0, 1e-6)
                print(f"t={world.t_s:7.1f}s ({rate:.1f}x)  " + "  ".join(parts), flush=True)
    return 0
