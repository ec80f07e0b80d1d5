"""NMEA 0183 GGA / RMC from a GPS on a serial port or on UDP.

Every sentence must carry a valid ``*hh`` checksum (XOR of the characters between ``$`` and
``*``); one without, or with a wrong one, is counted and dropped. Only GGA and RMC from any
talker (GP, GN, GL, GA, BD, ...) are used; other sentences are counted as ignored. A GGA of
fix quality 0 or an RMC of status ``V`` is a lost fix: it is passed on flagged, so the
track says the fix is lost, and its (stale) position is never used.

Sources: ``udp:HOST:PORT`` (binds HOST:PORT, default host 127.0.0.1) or ``serial:DEVICE[:BAUD]``
(a tty opened raw with termios, default 4800 baud as NMEA 0183 specifies), or a bare
``/dev/...`` path. Fixes are stamped with the mission clock at receipt.
"""

from __future__ import annotations

import os
import socket
import termios
import tty
from collections import Counter
from dataclasses import dataclass

from companion.frames import GeoOrigin
from companion.messages import TrackPoint
from gcs_bridge.routes import MAX_CONVOY_SPEED_M_S
from gcs_bridge.sources.base import Fix, JumpGuard

MAX_LINE = 120  # NMEA 0183 sentences are at most 82 characters; be a little lenient
_BAUDS = {4800: termios.B4800, 9600: termios.B9600, 19200: termios.B19200,
          38400: termios.B38400, 57600: termios.B57600, 115200: termios.B115200}


class NmeaError(ValueError):
    def __init__(self, kind: str, message: str) -> None:
        super().__init__(f"{kind}: {message}")
        self.kind = kind


@dataclass(frozen=True, slots=True)
class NmeaFix:
    kind: str  # "GGA" or "RMC"
    lat_deg: float | None
    lon_deg: float | None
    fix_ok: bool
    reason: str = ""
    alt_m: float | None = None


def checksum(body: str) -> int:
    c = 0
    for ch in body:
        c ^= ord(ch)
    return c


def _latlon(value: str, hemi: str, deg_digits: int, what: str) -> float:
    if not value:
        raise NmeaError("field", f"empty {what}")
    try:
        deg = int(value[:deg_digits])
        minutes = float(value[deg_digits:])
    except ValueError:
        raise NmeaError("field", f"{what} {value!r} is not ddmm.mmmm") from None
    if not 0 <= minutes < 60:
        raise NmeaError("field", f"{what} minutes {minutes!r} out of range")
    v = deg + minutes / 60.0
    if hemi in ("S", "W"):
        v = -v
    elif hemi not in ("N", "E"):
        raise NmeaError("field", f"{what} hemisphere {hemi!r}")
    limit = 90.0 if what == "latitude" else 180.0
    if abs(v) > limit:
        raise NmeaError("field", f"{what} {v!r} out of range")
    return v


def parse_sentence(line: str) -> NmeaFix | None:
    """A GGA/RMC fix, ``None`` for a valid sentence of another type; NmeaError if bad."""
    s = line.strip()
    if not s.startswith("$"):
        raise NmeaError("malformed", "sentence does not start with '$'")
    if len(s) > MAX_LINE:
        raise NmeaError("malformed", f"sentence longer than {MAX_LINE} characters")
    body, star, cs = s[1:].partition("*")
    if not star:
        raise NmeaError("checksum", "no *hh checksum")
    try:
        want = int(cs[:2], 16)
    except ValueError:
        raise NmeaError("checksum", f"checksum {cs!r} is not hex") from None
    if len(cs) != 2 or checksum(body) != want:
        raise NmeaError("checksum", f"checksum {cs!r} != {checksum(body):02X}")
    f = body.split(",")
    kind = f[0][-3:] if len(f[0]) == 5 else ""
    if kind == "GGA":
        if len(f) < 10:
            raise NmeaError("malformed", "GGA with fewer than 10 fields")
        quality = f[6]
        if quality in ("", "0"):
            return NmeaFix("GGA", None, None, False, "GPS fix lost (GGA quality 0)")
        if quality == "6":
            return NmeaFix("GGA", None, None, False, "GPS dead reckoning only (GGA quality 6)")
        lat = _latlon(f[2], f[3], 2, "latitude")
        lon = _latlon(f[4], f[5], 3, "longitude")
        alt = float(f[9]) if f[9] else None
        return NmeaFix("GGA", lat, lon, True, "", alt)
    if kind == "RMC":
        if len(f) < 7:
            raise NmeaError("malformed", "RMC with fewer than 7 fields")
        if f[2] != "A":
            return NmeaFix("RMC", None, None, False, "GPS fix lost (RMC status V)")
        if len(f) > 12 and f[12] == "N":
            return NmeaFix("RMC", None, None, False, "GPS fix lost (RMC mode N)")
        return NmeaFix("RMC", _latlon(f[3], f[4], 2, "latitude"),
                       _latlon(f[5], f[6], 3, "longitude"), True)
    return None


def make_sentence(body: str) -> str:
    """``$body*hh`` with a correct checksum (for tests and simulators)."""
    return f"${body}*{checksum(body):02X}\r\n"


# --- transports ----------------------------------------------------------------------------
class _UdpLines:
    def __init__(self, host: str, port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind((host, port))
        self.sock.setblocking(False)

    def read(self) -> bytes:
        out = b""
        while True:
            try:
                data = self.sock.recv(4096)
            except (BlockingIOError, InterruptedError):
                return out
            out += data if data.endswith(b"\n") else data + b"\r\n"

    def close(self) -> None:
        self.sock.close()


class _SerialLines:
    def __init__(self, device: str, baud: int) -> None:
        if baud not in _BAUDS:
            raise ValueError(f"baud {baud} not one of {sorted(_BAUDS)}")
        self.fd = os.open(device, os.O_RDONLY | os.O_NOCTTY | os.O_NONBLOCK)
        try:
            if os.isatty(self.fd):
                tty.setraw(self.fd)
                attrs = termios.tcgetattr(self.fd)
                attrs[4] = attrs[5] = _BAUDS[baud]
                termios.tcsetattr(self.fd, termios.TCSANOW, attrs)
        except termios.error:
            os.close(self.fd)
            raise

    def read(self) -> bytes:
        out = b""
        while True:
            try:
                data = os.read(self.fd, 4096)
            except (BlockingIOError, InterruptedError):
                return out
            except OSError:  # pty master closed, device unplugged
                return out
            if not data:
                return out
            out += data

    def close(self) -> None:
        os.close(self.fd)


def open_transport(spec: str) -> _UdpLines | _SerialLines:
    """``udp:[HOST:]PORT``, ``serial:DEVICE[:BAUD]`` or ``/dev/...``."""
    if spec.startswith("udp:"):
        rest = spec[4:]
        host, _, port_s = rest.rpartition(":")
        try:
            port = int(port_s)
        except ValueError:
            raise ValueError(f"NMEA source {spec!r}: port {port_s!r} is not a number") from None
        return _UdpLines(host or "127.0.0.1", port)
    if spec.startswith("serial:") or spec.startswith("/dev/"):
        rest = spec[7:] if spec.startswith("serial:") else spec
        dev, _, baud_s = rest.partition(":")
        return _SerialLines(dev, int(baud_s) if baud_s else 4800)
    raise ValueError(f"NMEA source {spec!r} must be udp:HOST:PORT or serial:DEVICE[:BAUD]")


class NmeaSource:
    """Convoy fixes from NMEA GGA/RMC; see the module docstring."""

    def __init__(self, spec: str, origin: GeoOrigin,
                 max_speed_m_s: float = MAX_CONVOY_SPEED_M_S) -> None:
        self.name = f"nmea:{spec}"
        self.origin = origin
        self.counters: Counter[str] = Counter()
        self.guard = JumpGuard(max_speed_m_s)
        self._io = open_transport(spec)
        self._buf = b""

    def poll(self, now_s: float) -> list[Fix]:
        self._buf += self._io.read()
        *lines, self._buf = self._buf.split(b"\n")
        if len(self._buf) > 4 * MAX_LINE:  # garbage without newlines
            self.counters["malformed"] += 1
            self._buf = b""
        out: list[Fix] = []
        for raw in lines:
            if not raw.strip():
                continue
            try:
                nf = parse_sentence(raw.decode("ascii"))
            except UnicodeDecodeError:
                self.counters["malformed"] += 1
                continue
            except NmeaError as exc:
                self.counters[exc.kind] += 1
                continue
            if nf is None:
                self.counters["ignored"] += 1
                continue
            self.counters[nf.kind] += 1
            if not nf.fix_ok or nf.lat_deg is None or nf.lon_deg is None:
                self.counters["no_fix"] += 1
                out.append(Fix(now_s, 0.0, 0.0, False, nf.reason))
                continue
            e = self.origin.to_enu(nf.lat_deg, nf.lon_deg, self.origin.alt_m)
            fix = self.guard.check(Fix(now_s, float(e[0]), float(e[1])))
            if not fix.fix_ok:
                self.counters["jump"] += 1
            out.append(fix)
        return out

    def planned(self, now_s: float, horizon_s: float, step_s: float) -> list[TrackPoint]:
        return []

    def close(self) -> None:
        self._io.close()

    def __enter__(self) -> NmeaSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
