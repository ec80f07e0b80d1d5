"""The companion's MAVLink link: connection strings, its own heartbeat, telemetry in, commands out.

``parse_connection`` accepts pymavlink and MAVSDK spellings (``udpin:H:P``, ``udpin://H:P``,
``udpout:``, ``udp:`` (= udpin), ``tcp:`` / ``tcpout://`` (connect), ``tcpin:`` (listen),
``/dev/ttyX[,baud]``, ``serial:///dev/ttyX:baud``) and refuses anything else with a message.

:class:`MavlinkLink` (a context manager) sends its own HEARTBEAT as MAV_TYPE_ONBOARD_CONTROLLER
from component 191, waits for an autopilot heartbeat, tells ArduPilot from PX4 by it, and turns
telemetry into one :class:`~companion.datatypes.VehicleState` in the local ENU frame (through
``companion.frames`` only). Every field is validated: garbage, NaN, out-of-range values and
messages from other systems are counted per kind (logged once per kind) and dropped. When the
autopilot falls silent the link reports it and reopens the port every ``reconnect_s`` without
ever raising into the caller.
"""

from __future__ import annotations

import contextlib
import logging
import math
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

from pymavlink import mavutil

from companion.clock import Clock
from companion.datatypes import VehicleState
from companion.frames import GeoOrigin
from companion.mavlink_telemetry import ARDUPILOT, PX4, TelemetryDecoder
from companion.signing import SigningConfig, enable_signing, signing_counters

log = logging.getLogger("companion.mavlink")
mav = mavutil.mavlink

COMPANION_COMPONENT = 191  # MAV_COMP_ID_ONBOARD_COMPUTER
STREAM_RATES_HZ = {
    mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 10.0,
    mav.MAVLINK_MSG_ID_ATTITUDE: 10.0,
    mav.MAVLINK_MSG_ID_VFR_HUD: 5.0,
    mav.MAVLINK_MSG_ID_SYSTEM_TIME: 2.0,
}


class LinkConfigError(ValueError):
    """A connection string cannot be used; the message says why."""


@dataclass(frozen=True, slots=True)
class LinkSpec:
    kind: str  # udpin, udpout, tcp, tcpin, serial
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 0

    def pymavlink_device(self) -> str:
        if self.kind == "serial":
            return self.device
        return f"{self.kind}:{self.host}:{self.port}"

    def __str__(self) -> str:
        if self.kind == "serial":
            return f"serial {self.device} at {self.baud} baud"
        return f"{self.kind} {self.host}:{self.port}"


_ALIASES = {"udp": "udpin", "udpin": "udpin", "udpout": "udpout", "tcp": "tcp",
            "tcpout": "tcp", "tcpin": "tcpin"}
_BAUDS = (9600, 19200, 38400, 57600, 115200, 230400, 460800, 500000, 921600, 1500000, 3000000)


def parse_connection(text: str) -> LinkSpec:
    """A MAVLink connection string (pymavlink or MAVSDK spelling) -> :class:`LinkSpec`."""
    s = text.strip()
    if not s:
        raise LinkConfigError("empty MAVLink connection string")
    if s.startswith("serial://"):
        rest = s[len("serial://"):]
        dev, _, baud_s = rest.rpartition(":") if rest.count(":") else (rest, "", "")
        return _serial(dev or rest, baud_s or "57600", text)
    if s.startswith("/dev/") or s.startswith("COM"):
        dev, _, baud_s = s.partition(",")
        return _serial(dev, baud_s or "115200", text)
    scheme, sep, rest = s.partition("://")
    if not sep:
        scheme, sep, rest = s.partition(":")
    if not sep or scheme not in _ALIASES:
        raise LinkConfigError(
            f"MAVLink connection {text!r}: unknown scheme {scheme!r} (use udpin:HOST:PORT, "
            "udpout:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT or /dev/ttyX,BAUD)"
        )
    host, _, port_s = rest.rpartition(":")
    if not host or not port_s:
        raise LinkConfigError(f"MAVLink connection {text!r}: expected {scheme}:HOST:PORT")
    try:
        port = int(port_s)
    except ValueError:
        raise LinkConfigError(f"MAVLink connection {text!r}: port {port_s!r} is not a number") from None
    if not 1 <= port <= 65535:
        raise LinkConfigError(f"MAVLink connection {text!r}: port {port} not in 1..65535")
    if any(c.isspace() for c in host):
        raise LinkConfigError(f"MAVLink connection {text!r}: bad host {host!r}")
    return LinkSpec(kind=_ALIASES[scheme], host=host, port=port)


def _serial(dev: str, baud_s: str, text: str) -> LinkSpec:
    try:
        baud = int(baud_s)
    except ValueError:
        raise LinkConfigError(f"MAVLink connection {text!r}: baud {baud_s!r} is not a number") from None
    if baud not in _BAUDS:
        raise LinkConfigError(f"MAVLink connection {text!r}: baud {baud} is not a standard rate")
    if not dev:
        raise LinkConfigError(f"MAVLink connection {text!r}: no serial device")
    return LinkSpec(kind="serial", device=dev, baud=baud)


@dataclass(frozen=True, slots=True)
class CommandAck:
    command: int
    result: int
    stamp_s: float


class MavlinkLink:
    """One MAVLink link to one autopilot. Thread-safe: a reader thread (``start``) or the
    caller (``pump``) receives; any thread may send."""

    def __init__(
        self,
        spec: LinkSpec,
        *,
        clock: Clock,
        origin: GeoOrigin,
        timeout_s: float = 3.0,
        target_system: int | None = None,
        silence_clock: Clock | None = None,
        reconnect_s: float = 2.0,
        tlog_path: str | Path | None = None,
        on_time: Callable[[float], None] | None = None,
        use_telemetry_time: bool = False,
        signing: SigningConfig | None = None,
    ) -> None:
        self.spec = spec
        self.signing = signing  # MAVLink2 signing (companion.signing); None: off
        self.clock = clock
        self.silence_clock: Clock = silence_clock if silence_clock is not None else _Wall()
        self.timeout_s = timeout_s
        self.reconnect_s = reconnect_s
        self.tlog_path = Path(tlog_path) if tlog_path else None
        self._conn: Any = None
        self._tlog: BinaryIO | None = None
        self._lock = threading.RLock()
        self._send_lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._last_open_s = -math.inf
        self._last_hb_sent_s = -math.inf
        self.decoder = TelemetryDecoder(
            origin=origin,
            target_system=target_system,
            on_time=on_time,
            use_telemetry_time=use_telemetry_time,
            now=clock.now,
        )
        self._last_heartbeat_rx_s = -math.inf
        self._last_rx_s = -math.inf  # any accepted message from our autopilot
        self.reconnects = 0
        self.open_errors = 0
        self._streams_requested = False
        self.system_status = int(mav.MAV_STATE_STANDBY)  # the loop sets it from its state

    # --- lifetime -------------------------------------------------------------------------
    def __enter__(self) -> MavlinkLink:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def open(self) -> None:
        """Open the port (raises OSError for an unusable one at start-up)."""
        with self._lock:
            self._last_open_s = self.silence_clock.now()
            kwargs: dict[str, Any] = {
                "source_system": self.decoder.target_system or 1,
                "source_component": COMPANION_COMPONENT,
                "robust_parsing": True,
                "dialect": "ardupilotmega",
            }
            if self.spec.kind == "serial":
                kwargs["baud"] = self.spec.baud
            if self.spec.kind == "tcp":
                kwargs["retries"] = 0
            self._conn = mavutil.mavlink_connection(self.spec.pymavlink_device(), **kwargs)
            if self.signing is not None:
                enable_signing(self._conn, self.signing)
            self._streams_requested = False
            if self.tlog_path is not None and self._tlog is None:
                self._tlog = self.tlog_path.open("ab")
        self.send_heartbeat()

    def close(self) -> None:
        self.stop()
        with self._lock:
            if self._conn is not None:
                with contextlib.suppress(OSError):
                    self._conn.close()
                self._conn = None
            if self._tlog is not None:
                self._tlog.close()
                self._tlog = None

    def start(self) -> None:
        """Receive in a daemon thread (the run command does this; tests may ``pump``)."""
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._reader, name="mavlink-rx", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        self._thread = None

    def _reader(self) -> None:
        while not self._stop.is_set():
            try:
                self.pump(blocking_s=0.05)
                self.keepalive()
            except Exception as exc:  # never let the reader die: count and carry on
                self.decoder.count("reader_error", f"{exc.__class__.__name__}: {exc}")
                self._stop.wait(0.05)

    # --- receiving ------------------------------------------------------------------------
    def pump(self, blocking_s: float = 0.0, max_msgs: int = 500) -> int:
        """Receive and decode what has arrived (waiting up to ``blocking_s`` for the first)."""
        n = 0
        while n < max_msgs:
            conn = self._conn
            if conn is None:
                return n
            try:
                if n == 0 and blocking_s > 0:
                    msg = conn.recv_match(blocking=True, timeout=blocking_s)
                else:
                    msg = conn.recv_match(blocking=False)
            except (OSError, ValueError, struct.error, IndexError) as exc:
                self.decoder.count("receive_error", str(exc))
                return n
            except Exception as exc:  # a mangled frame can raise anything in a parser
                self.decoder.count("garbage", f"{exc.__class__.__name__}: {exc}")
                continue
            if msg is None:
                return n
            n += 1
            if self._tlog is not None and msg.get_type() != "BAD_DATA":
                self._write_tlog(msg.get_msgbuf())
            kind = self.decoder.handle(msg)
            if kind == "heartbeat":
                self._last_heartbeat_rx_s = self._last_rx_s = self.silence_clock.now()
            elif kind != "dropped" and not self.silent():
                # from our autopilot and well formed: the link stays alive. Once it was
                # silent, only a heartbeat (fresh mode and arming) brings it back.
                self._last_rx_s = self.silence_clock.now()
                if conn.mav.srcSystem != self.decoder.target_system:
                    conn.mav.srcSystem = self.decoder.target_system
                if not self._streams_requested:
                    self.request_streams()
        return n

    def keepalive(self) -> None:
        """Heartbeat at 1 Hz; reopen the port while the autopilot is silent."""
        now = self.silence_clock.now()
        if now - self._last_hb_sent_s >= 1.0:
            self.send_heartbeat()
        if self.silent() and now - self._last_open_s >= self.reconnect_s:
            self.reconnect()

    def reconnect(self) -> None:
        with self._lock:
            self.reconnects += 1
            if self._conn is not None:
                with contextlib.suppress(OSError):
                    self._conn.close()
                self._conn = None
            try:
                self.open()
            except Exception as exc:  # port gone (USB unplugged, TCP refused): try again later
                self.open_errors += 1
                self._last_open_s = self.silence_clock.now()
                self.decoder.count("open_error", f"{exc.__class__.__name__}: {exc}")

    # --- state ----------------------------------------------------------------------------
    def heartbeat_age_s(self) -> float:
        return self.silence_clock.now() - self._last_heartbeat_rx_s

    def rx_age_s(self) -> float:
        """Seconds since the last accepted message of any kind from our autopilot."""
        return self.silence_clock.now() - self._last_rx_s

    def silent(self) -> bool:
        """Nothing accepted from our autopilot for ``timeout_s`` (or no heartbeat ever).

        While the link is up, any well-formed message from the autopilot keeps it up: on a
        lossy radio three 1 Hz heartbeats in a row are lost far more often than all of the
        10-50 Hz telemetry. Once silent (a gap longer than ``timeout_s`` on the silence
        clock, also one seen only afterwards when that clock jumped), the link is back only
        with the next heartbeat.
        """
        if math.isinf(self._last_heartbeat_rx_s):
            return True
        return self.rx_age_s() > self.timeout_s

    def wait_autopilot(self, wall_timeout_s: float) -> bool:
        """Block (pumping) until an autopilot heartbeat arrived; False after the timeout."""
        deadline = time.monotonic() + wall_timeout_s
        while time.monotonic() < deadline:
            self.pump(blocking_s=0.1)
            self.keepalive()
            if self.decoder.autopilot and not self.silent():
                return True
        return False

    @property
    def autopilot(self) -> str:
        """"ardupilot", "px4" or "" (none seen yet / unsupported)."""
        return self.decoder.autopilot

    @property
    def counters(self) -> dict[str, int]:
        out = self.decoder.counters_copy()
        conn = self._conn
        if self.signing is not None and conn is not None:
            out.update(signing_counters(conn))
        return out

    def state(self) -> VehicleState | None:
        """The latest complete, fresh vehicle state, or None (also while the link is silent)."""
        if self.silent():
            return None
        return self.decoder.state(max_age_s=self.timeout_s)

    def ack(self, command: int) -> CommandAck | None:
        a = self.decoder.acks.get(command)
        return CommandAck(command, a[0], a[1]) if a is not None else None

    # --- sending --------------------------------------------------------------------------
    def _write_tlog(self, buf: bytes) -> None:
        if self._tlog is not None:
            self._tlog.write(struct.pack(">Q", int(time.time() * 1e6)) + bytes(buf))

    def send(self, msg: Any) -> bool:
        """Send one pymavlink message; False (counted) if the port is not usable."""
        conn = self._conn
        if conn is None:
            return False
        try:
            with self._send_lock:
                conn.mav.send(msg)
                if self._tlog is not None:
                    self._write_tlog(msg.get_msgbuf())
        except (OSError, ValueError, OverflowError, struct.error) as exc:
            self.decoder.count("send_error", str(exc))
            return False
        return True

    def request_streams(self) -> None:
        """Ask for the telemetry the loop needs at useful rates (SET_MESSAGE_INTERVAL), so a
        serial link with low SRx_ rates still carries it."""
        self._streams_requested = True
        for msg_id, hz in STREAM_RATES_HZ.items():
            self.command_long(mav.MAV_CMD_SET_MESSAGE_INTERVAL, float(msg_id), 1e6 / hz)

    def _mav(self) -> Any:
        conn = self._conn
        return conn.mav if conn is not None else mavutil.mavlink.MAVLink(None)

    def send_heartbeat(self) -> bool:
        self._last_hb_sent_s = self.silence_clock.now()
        return self.send(self._mav().heartbeat_encode(
            mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID, 0, 0, self.system_status
        ))

    def command_int(self, command: int, frame: int, p1: float = 0.0, p2: float = 0.0,
                    p3: float = 0.0, p4: float = 0.0, x: int = 0, y: int = 0,
                    z: float = 0.0) -> bool:
        self.decoder.acks.pop(command, None)
        return self.send(self._mav().command_int_encode(
            self.decoder.target_system or 1, self.decoder.target_component, frame, command,
            0, 0, p1, p2, p3, p4, x, y, z
        ))

    def command_long(self, command: int, *params: float) -> bool:
        self.decoder.acks.pop(command, None)
        p = [*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
        return self.send(self._mav().command_long_encode(
            self.decoder.target_system or 1, self.decoder.target_component, command, 0, *p
        ))

    def set_attitude_target(self, type_mask: int, q: tuple[float, float, float, float],
                            thrust: float = 0.0) -> bool:
        return self.send(self._mav().set_attitude_target_encode(
            self._boot_ms(), self.decoder.target_system or 1, self.decoder.target_component,
            type_mask, list(q), 0.0, 0.0, 0.0, thrust
        ))

    def set_position_target_global_int(self, type_mask: int, lat_e7: int, lon_e7: int,
                                       alt_m: float,
                                       vel_ned: tuple[float, float, float]) -> bool:
        """Position (+velocity) setpoint, altitude AMSL (MAV_FRAME_GLOBAL_INT)."""
        return self.send(self._mav().set_position_target_global_int_encode(
            self._boot_ms(), self.decoder.target_system or 1, self.decoder.target_component,
            mav.MAV_FRAME_GLOBAL_INT, type_mask, lat_e7, lon_e7, alt_m, *vel_ned,
            0, 0, 0, 0, 0
        ))

    def statustext(self, severity: int, text: str) -> bool:
        ok = True
        clean = text.encode("ascii", "replace")[:200]
        for i in range(0, max(len(clean), 1), 50):
            ok &= self.send(self._mav().statustext_encode(severity, clean[i:i + 50]))
        return ok

    def named_value_float(self, name: str, value: float) -> bool:
        if not math.isfinite(value):
            return False
        return self.send(self._mav().named_value_float_encode(
            self._boot_ms(), name.encode("ascii")[:10], float(value)
        ))

    def _boot_ms(self) -> int:
        return int(max(0.0, self.clock.now()) * 1000) & 0xFFFFFFFF


class _Wall:
    """Wall-clock silence detection (a stalled simulator must still count as silence)."""

    def now(self) -> float:
        return time.monotonic()

    def sleep_until(self, t_s: float) -> None:  # pragma: no cover - unused
        raise NotImplementedError


__all__ = [
    "ARDUPILOT",
    "COMPANION_COMPONENT",
    "PX4",
    "CommandAck",
    "LinkConfigError",
    "LinkSpec",
    "MavlinkLink",
    "parse_connection",
]
