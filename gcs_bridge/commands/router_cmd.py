"""``relay-gcs router --zenoh-config FILE``: run the GCS's Zenoh router (the one every
companion and GCS tool connects to in client mode) from a router config, e.g.
``companion/deploy/zenoh-tls-router.json5`` (TLS, mTLS, access control by certificate CN)
or ``zenoh-secure-router.json5`` (user/password, access control by user name).

The config must say ``mode: "router"`` and name its listen endpoints (or give ``--listen``):
a client config given by mistake is refused rather than turned into a router listening on
zenoh's default ``tcp/[::]:7447``. Certificate files are checked before the router opens
(``companion.zenoh_tls``). Runs until Ctrl-C / SIGTERM (or ``--for-s``).

Example::

    relay-gcs router --zenoh-config /etc/convoy-relay/zenoh-tls-router.json5
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import signal
import sys
import threading
import time
from typing import Any

from companion.zenoh_session import (
    ZenohConfigError,
    add_zenoh_arguments,
    build_config,
    open_session,
    options_from_args,
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--for-s", type=float, default=None, metavar="SECONDS",
                   help="stop after this many seconds (default: until Ctrl-C / SIGTERM)")
    add_zenoh_arguments(p)


def _get(conf: Any, key: str) -> Any:
    raw = conf.get_json(key)
    return json.loads(raw) if isinstance(raw, str) else raw


def _checked(args: argparse.Namespace) -> tuple[Any, list[str], str]:
    if args.zenoh_mode is not None:
        raise ZenohConfigError("--zenoh-mode does not apply: a router's mode is router")
    opts = options_from_args(args)
    if not opts.config_file:
        opts = dataclasses.replace(opts, extra={"mode": "router"})
    conf = build_config(opts)
    mode = _get(conf, "mode") or "peer"
    if mode != "router":
        raise ZenohConfigError(f"{opts.config_file} has mode {mode!r}: relay-gcs router needs a "
                               "router config (mode: \"router\"), e.g. zenoh-tls-router.json5")
    listen = _get(conf, "listen/endpoints")
    if not isinstance(listen, list) or not listen:
        raise ZenohConfigError("no listen endpoint: set listen.endpoints in the config "
                               "(e.g. [\"tls/<GCS address>:7447\"]) or give --listen")
    tls = _get(conf, "transport/link/tls") or {}
    acl = bool(_get(conf, "access_control/enabled"))
    usr = _get(conf, "transport/auth/usrpwd/dictionary_file") is not None
    notes = [f"mTLS {'on' if tls.get('enable_mtls') else 'off'}" if any(
        e.startswith("tls/") for e in listen) else "no TLS",
        f"user/password {'on' if usr else 'off'}", f"access control {'on' if acl else 'OFF'}"]
    return opts, [str(e) for e in listen], ", ".join(notes)


def run(args: argparse.Namespace) -> int:
    stop = threading.Event()
    try:
        opts, listen, notes = _checked(args)
        with open_session(opts) as session:
            print(f"Zenoh router up: {session.zid()} listening on {', '.join(listen)} ({notes})",
                  flush=True)
            if threading.current_thread() is threading.main_thread():
                signal.signal(signal.SIGTERM, lambda *_: stop.set())
            t_end = None if args.for_s is None else time.monotonic() + args.for_s
            try:
                while not stop.wait(0.5):
                    if t_end is not None and time.monotonic() >= t_end:
                        break
            except KeyboardInterrupt:
                pass
        print("Zenoh router: stopped", flush=True)
    except ZenohConfigError as exc:
        print(f"relay-gcs router: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # zenoh's own error: a port in use, an unusable certificate
        print(f"relay-gcs router: cannot open the router: {str(exc).split(' at /')[0]}",
              file=sys.stderr)
        return 2
    return 0
