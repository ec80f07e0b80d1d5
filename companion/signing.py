"""MAVLink2 message signing for the companion's autopilot link (pymavlink ``setup_signing``).

The 32-byte secret key is read from a file that only its owner may read (mode 0600 or
0400; anything readable or writable by group or others is refused, as ssh refuses a
private key). The file holds one of:

- 32 raw bytes;
- 64 hexadecimal characters (one line);
- a passphrase (one line of text): the key is SHA-256(passphrase), which is exactly what
  MAVProxy's ``signing setup <passphrase>`` sets, so the same file works for both.

With signing on, everything the companion sends is signed (MAVLink2 with the signature
block, link id and 10-us timestamp), and incoming traffic is checked: a wrong signature is
always refused; an unsigned message is refused too when ``require_signed`` (the default),
except RADIO_STATUS (unsigned from SiK radios, as ArduPilot also allows). Refusals reach the
telemetry decoder as BAD_DATA ("Invalid signature") and are counted there.

No sockets here: :func:`enable_signing` takes a pymavlink connection (``mavfile``).
"""

from __future__ import annotations

import hashlib
import os
import stat
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav2

KEY_LEN = 32
# unsigned messages accepted even when signed traffic is required (ArduPilot accepts these)
UNSIGNED_ALLOWED = frozenset({mav2.MAVLINK_MSG_ID_RADIO_STATUS})


class SigningError(ValueError):
    """The key file cannot be used; the message says why and how to fix it."""


@dataclass(frozen=True, slots=True)
class SigningConfig:
    key: bytes
    require_signed: bool = True
    link_id: int = 0
    source: str = ""

    def __post_init__(self) -> None:
        if len(self.key) != KEY_LEN:
            raise SigningError(f"signing key must be {KEY_LEN} bytes, got {len(self.key)}")
        if not 0 <= self.link_id <= 255:
            raise SigningError(f"signing link id {self.link_id} not in 0..255")

    def __repr__(self) -> str:  # never print the key
        return (f"SigningConfig(source={self.source!r}, require_signed={self.require_signed}, "
                f"link_id={self.link_id})")


def key_from_passphrase(passphrase: str) -> bytes:
    """MAVProxy's ``signing setup <passphrase>``: SHA-256 of the passphrase's UTF-8 bytes."""
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def parse_key(raw: bytes, where: str = "key") -> bytes:
    """32 raw bytes, 64 hex characters, or a passphrase (see the module docstring). A file
    whose content is one line of printable text is a hex key or a passphrase; otherwise
    it must be exactly 32 raw bytes."""
    try:
        text = raw.decode("utf-8").removesuffix("\n").removesuffix("\r")
        printable = bool(text) and text.isprintable()
    except UnicodeDecodeError:
        printable = False
    if not printable:
        if len(raw) == KEY_LEN:
            return bytes(raw)
        if not raw.strip():
            raise SigningError(f"{where}: the key file is empty")
        raise SigningError(f"{where}: neither 32 raw bytes nor one line of text (64 hex "
                           "digits or a passphrase)")
    if len(text) == 2 * KEY_LEN and all(c in "0123456789abcdefABCDEF" for c in text):
        return bytes.fromhex(text)
    if len(text.strip()) < 8:
        raise SigningError(f"{where}: a passphrase of {len(text.strip())} characters is too "
                           "short (use at least 8, or 64 hex digits)")
    return key_from_passphrase(text)


def load_key_file(path: str | Path) -> bytes:
    """Read a key file, refusing one that group or others may read or write."""
    p = Path(path)
    try:
        st = p.stat()
    except OSError as exc:
        raise SigningError(f"{p}: cannot read the signing key file ({exc.strerror or exc})") \
            from exc
    if not stat.S_ISREG(st.st_mode):
        raise SigningError(f"{p}: the signing key must be a regular file")
    mode = stat.S_IMODE(st.st_mode)
    if mode & 0o077:
        who = "everyone" if mode & 0o007 else "its group"
        raise SigningError(
            f"{p}: signing key file has mode {mode:04o}, readable or writable by {who}; "
            f"refusing it. Fix with: chmod 600 {p}")
    if hasattr(os, "getuid") and st.st_uid != os.getuid():
        raise SigningError(f"{p}: signing key file is owned by uid {st.st_uid}, not by us "
                           f"(uid {os.getuid()})")
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise SigningError(f"{p}: cannot read the signing key file ({exc.strerror or exc})") \
            from exc
    return parse_key(raw, str(p))


def load_signing(path: str | Path, *, require_signed: bool = True,
                 link_id: int = 0) -> SigningConfig:
    return SigningConfig(load_key_file(path), require_signed=require_signed, link_id=link_id,
                         source=str(path))


def allow_unsigned(require_signed: bool) -> Callable[[Any, int], bool]:
    """pymavlink's allow_unsigned_callback: which unsigned messages are still accepted."""
    def cb(_mav: Any, msg_id: int) -> bool:
        return not require_signed or msg_id in UNSIGNED_ALLOWED
    return cb


def enable_signing(conn: Any, cfg: SigningConfig) -> None:
    """Make a pymavlink connection speak MAVLink2 and sign/check with ``cfg``'s key.

    A connection opened under the MAVLink1 dialect is switched to the v2 dialect first (as
    pymavlink does itself when it first hears MAVLink2), without changing the process-wide
    dialect."""
    if getattr(conn, "WIRE_PROTOCOL_VERSION", "2.0") != "2.0" or \
            getattr(conn.mav, "WIRE_PROTOCOL_VERSION", "2.0") != "2.0":
        old = conn.mav
        new = mav2.MAVLink(conn, srcSystem=old.srcSystem, srcComponent=old.srcComponent)
        new.robust_parsing = old.robust_parsing
        new.callback, new.callback_args, new.callback_kwargs = (
            old.callback, old.callback_args, old.callback_kwargs)
        new.send_callback, new.send_callback_args, new.send_callback_kwargs = (
            old.send_callback, old.send_callback_args, old.send_callback_kwargs)
        conn.mav = new
        conn.WIRE_PROTOCOL_VERSION = "2.0"
        conn.first_byte = False  # no auto-switch back
    conn.setup_signing(cfg.key, sign_outgoing=True,
                       allow_unsigned_callback=allow_unsigned(cfg.require_signed),
                       link_id=cfg.link_id)


def signing_counters(conn: Any) -> dict[str, int]:
    s = conn.mav.signing
    return {"sig_good": int(s.goodsig_count), "sig_bad": int(s.badsig_count),
            "sig_unsigned_accepted": int(s.unsigned_count),
            "sig_rejected": int(s.reject_count)}


__all__ = ["SigningConfig", "SigningError", "allow_unsigned", "enable_signing",
           "key_from_passphrase", "load_key_file", "load_signing", "parse_key",
           "signing_counters"]
