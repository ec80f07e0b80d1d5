"""Open a Zenoh session from a config file plus explicit overrides (as zenoh-python's
examples do). Shared by the companion and the GCS bridge.

Defaults are safe for a test bench and a field network alike: multicast scouting is off
(nothing is sent to a multicast group unless a config file turns it on), and endpoints are
only those given. Use ``connect=["tcp/127.0.0.1:7447"]`` style endpoints.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from companion.zenoh_tls import check_tls, tls_hint


class ZenohConfigError(ValueError):
    """The Zenoh config file or an override is not usable; the message says which."""


@dataclass(frozen=True, slots=True)
class ZenohOptions:
    config_file: str | None = None
    mode: str | None = None  # "peer" or "client"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    multicast_scouting: bool = False
    extra: dict[str, Any] = field(default_factory=dict)  # json5 path -> value


def _check_endpoint(ep: str) -> str:
    proto, sep, rest = ep.partition("/")
    if not sep or proto not in ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream") or not rest:
        raise ZenohConfigError(f"Zenoh endpoint {ep!r} is not of the form tcp/HOST:PORT")
    return ep


def build_config(opts: ZenohOptions) -> zenoh.Config:
    if opts.config_file:
        path = Path(opts.config_file)
        if not path.is_file():
            raise ZenohConfigError(f"Zenoh config file {path} does not exist")
        try:
            conf = zenoh.Config.from_file(str(path))
        except Exception as exc:  # zenoh raises its own error type
            raise ZenohConfigError(f"Zenoh config file {path}: {exc}") from exc
    else:
        conf = zenoh.Config()
    try:
        if not opts.config_file or not opts.multicast_scouting:
            conf.insert_json5("scouting/multicast/enabled", json.dumps(opts.multicast_scouting))
        if opts.mode is not None:
            if opts.mode not in ("peer", "client"):
                raise ZenohConfigError(f"Zenoh mode {opts.mode!r} must be 'peer' or 'client'")
            conf.insert_json5("mode", json.dumps(opts.mode))
        if opts.connect:
            conf.insert_json5(
                "connect/endpoints", json.dumps([_check_endpoint(e) for e in opts.connect])
            )
        if opts.listen:
            conf.insert_json5(
                "listen/endpoints", json.dumps([_check_endpoint(e) for e in opts.listen])
            )
        elif not opts.config_file:
            # zenoh's own default makes a peer listen on tcp/[::]:0, a port on every
            # interface of the board: without a config file, listen only where told.
            conf.insert_json5("listen/endpoints", "[]")
        for key, value in opts.extra.items():
            conf.insert_json5(key, json.dumps(value))
    except ZenohConfigError:
        raise
    except Exception as exc:
        raise ZenohConfigError(f"Zenoh config override rejected: {exc}") from exc
    check_tls(conf, ZenohConfigError)  # certificate files named in the config, before open
    return conf


class ZenohOpenError(ZenohConfigError):
    """zenoh.open failed (nothing answers a client, a port in use, a TLS handshake refused)."""


def open_session(opts: ZenohOptions) -> zenoh.Session:
    """Open a session (use it as a context manager: ``with open_session(o) as s:``)."""
    conf = build_config(opts)
    try:
        return zenoh.open(conf)
    except Exception as exc:  # zenoh.ZError; its text ends with a Rust source location
        raise ZenohOpenError(f"cannot open the Zenoh session: {str(exc).split(' at /')[0].rstrip()}"
                             f"{tls_hint(conf, str(exc))}") from exc


def add_zenoh_arguments(parser: Any) -> None:
    """The standard ``--zenoh-config/--connect/--listen/--zenoh-mode`` options."""
    parser.add_argument("--zenoh-config", default=None, help="Zenoh JSON5 config file")
    parser.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                        help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    parser.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                        help="Zenoh endpoint to listen on (repeatable)")
    parser.add_argument("--zenoh-mode", default=None, choices=["peer", "client"])


def options_from_args(args: Any, extra_listen: Sequence[str] = ()) -> ZenohOptions:
    return ZenohOptions(
        config_file=args.zenoh_config,
        mode=args.zenoh_mode,
        connect=tuple(args.connect),
        listen=tuple(args.listen) + tuple(extra_listen),
    )
