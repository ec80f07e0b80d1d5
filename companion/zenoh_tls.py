"""Check a Zenoh config's TLS section before ``zenoh.open``, so that an operator gets a
message naming the file and the fix instead of zenoh's "Unable to connect" or "peer sent no
certificates" (what zenoh 1.10 says for a missing CA file or a certificate that is not PEM).

The keys are those of zenoh 1.x, ``transport/link/tls/``: ``root_ca_certificate``,
``listen_certificate``, ``listen_private_key``, ``connect_certificate``,
``connect_private_key`` (file paths), ``enable_mtls``. Checked:

- each file named exists, is a readable regular file and holds a PEM block of its kind
  (``CERTIFICATE``; ``... PRIVATE KEY``); a private key readable or writable by everyone is
  refused (mode 0600, or 0640 with a group the service runs in);
- certificate and private key come in pairs (listen pair, connect pair);
- a ``tls/`` listen endpoint has the listen pair (or its ``*_base64`` form);
- a connect certificate is only sent when ``enable_mtls`` is true (zenoh 1.10 ignores it
  otherwise, and an mTLS router refuses the link), so a connect pair without it is refused;
- with ``enable_mtls`` a ``tls/`` connect endpoint needs the connect pair.
"""

from __future__ import annotations

import json
import stat
from collections.abc import Callable
from pathlib import Path
from typing import Any

PREFIX = "transport/link/tls/"
CERT_KEYS = ("root_ca_certificate", "listen_certificate", "connect_certificate")
KEY_KEYS = ("listen_private_key", "connect_private_key")


def _get(conf: Any, path: str) -> Any:
    raw = conf.get_json(path)
    return json.loads(raw) if isinstance(raw, str) else raw


def _endpoints(conf: Any, which: str, mode: str) -> list[str]:
    v = _get(conf, f"{which}/endpoints")
    if isinstance(v, dict):  # per-mode form {"router": [...], "peer": [...]}
        v = v.get(mode) or []
    return [str(e) for e in (v or [])]


def _check_file(name: str, value: Any, fail: Callable[[str], Exception]) -> None:
    where = f"{PREFIX}{name}"
    if not isinstance(value, str) or not value:
        raise fail(f"Zenoh TLS: {where} must be a file path, got {value!r}")
    p = Path(value)
    try:
        st = p.stat()
    except OSError as exc:
        raise fail(f"Zenoh TLS: {where} {p}: {exc.strerror or exc}") from None
    if not stat.S_ISREG(st.st_mode):
        raise fail(f"Zenoh TLS: {where} {p} is not a regular file")
    is_key = name in KEY_KEYS
    mode = stat.S_IMODE(st.st_mode)
    if is_key and mode & 0o007:
        raise fail(
            f"Zenoh TLS: {where} {p}: private key file has mode {mode:04o}, readable or "
            f"writable by everyone; refusing it. Fix with: chmod 600 {p} (or 640 with a "
            "group the service runs in)")
    try:
        text = p.read_bytes()[:1_000_000].decode("ascii", errors="replace")
    except OSError as exc:
        raise fail(f"Zenoh TLS: {where} {p}: cannot read it: {exc.strerror or exc}") from None
    if is_key:
        ok = "-----BEGIN " in text and "PRIVATE KEY-----" in text
        want = "a PEM private key (-----BEGIN PRIVATE KEY-----)"
    else:
        ok = "-----BEGIN CERTIFICATE-----" in text
        want = "a PEM certificate (-----BEGIN CERTIFICATE-----)"
    if not ok:
        raise fail(f"Zenoh TLS: {where} {p} is not {want}")


def check_tls(conf: Any, fail: Callable[[str], Exception]) -> None:
    """Raise ``fail(message)`` if the TLS part of ``conf`` (a ``zenoh.Config``) is unusable."""
    tls = _get(conf, PREFIX.rstrip("/")) or {}
    mode = _get(conf, "mode") or "peer"
    for name in CERT_KEYS + KEY_KEYS:
        if tls.get(name) is not None:
            _check_file(name, tls[name], fail)

    def has(side: str, what: str) -> bool:
        return tls.get(f"{side}_{what}") is not None or _get(
            conf, f"{PREFIX}{side}_{what}_base64") is not None

    for side in ("listen", "connect"):
        cert, key = has(side, "certificate"), has(side, "private_key")
        if cert != key:
            given, missing = ("certificate", "private_key") if cert else ("private_key",
                                                                          "certificate")
            raise fail(f"Zenoh TLS: {PREFIX}{side}_{given} is set but {side}_{missing} is not; "
                       "give both (the certificate and its private key)")
    listen_tls = [e for e in _endpoints(conf, "listen", mode) if e.startswith("tls/")]
    connect_tls = [e for e in _endpoints(conf, "connect", mode) if e.startswith("tls/")]
    if listen_tls and not has("listen", "certificate"):
        raise fail(f"Zenoh TLS: listen endpoint {listen_tls[0]} needs {PREFIX}listen_certificate "
                   "and listen_private_key (this node's certificate and key)")
    mtls = tls.get("enable_mtls") is True
    if has("connect", "certificate") and not mtls:
        raise fail(f"Zenoh TLS: {PREFIX}connect_certificate is set but enable_mtls is not true: "
                   "zenoh does not send the certificate then (a router with mTLS refuses the "
                   "link); set transport/link/tls/enable_mtls: true")
    if mtls and connect_tls and not has("connect", "certificate"):
        raise fail(f"Zenoh TLS: enable_mtls is true and {connect_tls[0]} is a TLS endpoint, but "
                   f"{PREFIX}connect_certificate / connect_private_key are not set (this "
                   "node's client certificate and key)")


def tls_hint(conf: Any, error: str) -> str:
    """What to check when zenoh could not connect over a ``tls/`` endpoint ("" otherwise)."""
    mode = _get(conf, "mode") or "peer"
    if "Unable to connect" not in error or not any(
            e.startswith("tls/") for e in _endpoints(conf, "connect", mode)):
        return ""
    return ("; over TLS check that the router's certificate is signed by the CA in "
            "root_ca_certificate and names the endpoint's address in its subjectAltName, and, "
            "if the router requires mTLS, that this node has its own certificate from that CA "
            "(connect_certificate, connect_private_key, enable_mtls: true)")
