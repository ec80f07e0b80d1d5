"""MAVLink endpoint of one emulated vehicle: a UDP ``udpin`` socket (replies go to whoever
sent last, as ArduPilot SITL does), a TCP server (any number of clients), the telemetry
streams at realistic rates in SIMULATOR time, the parameter protocol and the generic
commands (SET_MESSAGE_INTERVAL, REQUEST_MESSAGE, ...). Vehicle commands go to the
personality. Everything binds to 127.0.0.1 unless told otherwise.
"""

from __future__ import annotations

import contextlib
import math
import socket
import struct
import time
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav

from sim.autopilot.core import Vehicle, cmd_from, ip

# Default stream rates (Hz, sim time): what ArduPilot sends a companion with SRx rates of
# a typical setup (position/attitude 10 Hz) and what PX4 sends on its onboard link.
DEFAULT_RATES_HZ = {
    "HEARTBEAT": 1.0, "SYS_STATUS": 1.0, "SYSTEM_TIME": 2.0, "GLOBAL_POSITION_INT": 10.0,
    "ATTITUDE": 10.0, "VFR_HUD": 4.0, "GPS_RAW_INT": 2.0, "EXTENDED_SYS_STATE": 1.0,
    "HOME_POSITION": 0.2,
}
_MSG_IDS = {name: getattr(mav, f"MAVLINK_MSG_ID_{name}") for name in (
    *DEFAULT_RATES_HZ, "AUTOPILOT_VERSION", "COMMAND_ACK", "PARAM_VALUE")}
_ID_TO_NAME = {v: k for k, v in _MSG_IDS.items()}

_SENSORS = (mav.MAV_SYS_STATUS_SENSOR_3D_GYRO | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | mav.MAV_SYS_STATUS_SENSOR_3D_MAG | mav.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
            | mav.MAV_SYS_STATUS_SENSOR_DIFFERENTIAL_PRESSURE | mav.MAV_SYS_STATUS_SENSOR_GPS
            | mav.MAV_SYS_STATUS_AHRS | mav.MAV_SYS_STATUS_SENSOR_BATTERY)
_CAPS = (mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
         | mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
         | mav.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
         | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
         | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
         | mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT)


class EndpointError(OSError):
    """A socket could not be opened (port in use, bad address); the message says which."""


class _Writer:
    def __init__(self, ep: MavlinkEndpoint) -> None:
        self.ep = ep

    def write(self, buf: bytes) -> None:
        self.ep._write(buf)


class MavlinkEndpoint:
    """Sockets + MAVLink framing for one system id. Context manager."""

    def __init__(self, sysid: int, udp_port: int, tcp_port: int, compid: int = 1,
                 host: str = "127.0.0.1", signing_key: bytes | None = None) -> None:
        self.sysid = sysid
        self.signing_key = signing_key  # MAVLink2 signing: sign all, refuse unsigned/bad
        self.mav = mav.MAVLink(_Writer(self), srcSystem=sysid, srcComponent=compid)
        _sign(self.mav, signing_key)
        self._udp: socket.socket | None = None
        self._tcp: socket.socket | None = None
        self._clients: list[tuple[socket.socket, Any]] = []
        self._udp_peer: tuple[str, int] | None = None
        self._udp_parser = mav.MAVLink(None)
        self._udp_parser.robust_parsing = True
        _sign(self._udp_parser, signing_key)
        self.refused_signature = 0
        self.rx_count = 0
        self.bad_count = 0
        self._polls = 0
        try:
            if udp_port >= 0:
                self._udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                self._udp.setblocking(False)
                self._udp.bind((host, udp_port))
            if tcp_port >= 0:
                self._tcp = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                self._tcp.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                self._tcp.setblocking(False)
                self._tcp.bind((host, tcp_port))
                self._tcp.listen(4)
        except OSError as exc:
            self.close()
            raise EndpointError(
                f"system {sysid}: cannot open UDP {host}:{udp_port} / TCP {host}:{tcp_port}: "
                f"{exc.strerror or exc}") from exc

    @property
    def udp_port(self) -> int | None:
        return self._udp.getsockname()[1] if self._udp else None

    @property
    def tcp_port(self) -> int | None:
        return self._tcp.getsockname()[1] if self._tcp else None

    def __enter__(self) -> MavlinkEndpoint:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        for client, _ in self._clients:
            with contextlib.suppress(OSError):
                client.close()
        self._clients = []
        for s in (self._udp, self._tcp):
            if s is not None:
                with contextlib.suppress(OSError):
                    s.close()
        self._udp = self._tcp = None

    # --- I/O ------------------------------------------------------------------------------------
    def _write(self, buf: bytes) -> None:
        if self._udp is not None and self._udp_peer is not None:
            with contextlib.suppress(OSError):
                self._udp.sendto(buf, self._udp_peer)
        dead = []
        for c in self._clients:
            try:
                c[0].sendall(buf)
            except (BlockingIOError, InterruptedError):
                pass  # a slow TCP client loses this message, as a radio would
            except OSError:
                dead.append(c)
        for c in dead:
            self._drop(c)

    def _drop(self, c: tuple[socket.socket, Any]) -> None:
        with contextlib.suppress(OSError):
            c[0].close()
        if c in self._clients:
            self._clients.remove(c)

    def _parse(self, parser: Any, data: bytes) -> list[Any]:
        try:
            msgs = parser.parse_buffer(data) or []
        except Exception:  # pymavlink raises its own error types on garbage
            self.bad_count += 1
            return []
        out = [m for m in msgs if m.get_type() != "BAD_DATA"]
        self.bad_count += len(msgs) - len(out)
        self.refused_signature += sum(1 for m in msgs if m.get_type() == "BAD_DATA"
                                      and "signature" in str(getattr(m, "reason", "")))
        return out

    def poll(self) -> list[Any]:
        """Every message received since the last poll (never blocks)."""
        out: list[Any] = []
        if self._udp is not None:
            while True:
                try:
                    data, addr = self._udp.recvfrom(65535)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:
                    break  # e.g. ICMP port unreachable from a client that went away
                got = self._parse(self._udp_parser, data)
                if got or self.signing_key is None:  # with signing: only a signed sender
                    self._udp_peer = addr                # may become the reply address
                out += got
        self._polls += 1
        if self._tcp is not None:
            while self._polls % 6 == 0:  # new TCP clients are looked for at 10 Hz
                try:
                    s, _ = self._tcp.accept()
                except (BlockingIOError, InterruptedError, OSError):
                    break
                s.setblocking(False)
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                p = mav.MAVLink(None)
                p.robust_parsing = True
                _sign(p, self.signing_key)
                self._clients.append((s, p))
            for c in list(self._clients):
                while True:
                    try:
                        data = c[0].recv(65536)
                    except (BlockingIOError, InterruptedError):
                        break
                    except OSError:
                        self._drop(c)
                        break
                    if not data:
                        self._drop(c)
                        break
                    out += self._parse(c[1], data)
        self.rx_count += len(out)
        return out

    def send(self, name: str, **fields: Any) -> None:
        encode = getattr(self.mav, f"{name.lower()}_encode")
        self.mav.send(encode(**fields))


class Telemetry:
    """Streams, parameters and generic commands for one vehicle over one endpoint."""

    def __init__(self, vehicle: Vehicle, ep: MavlinkEndpoint, epoch_unix_s: float | None = None):
        self.v = vehicle
        self.ep = ep
        self.rates = dict(DEFAULT_RATES_HZ)
        self._next: dict[str, float] = dict.fromkeys(self.rates, 0.0)
        self._due = 0.0
        self.epoch_unix_s = time.time() if epoch_unix_s is None else epoch_unix_s
        self.int_params: frozenset[str] = frozenset(getattr(vehicle.p, "INT_PARAMS", ()))

    # --- incoming -------------------------------------------------------------------------------
    def handle(self, msg: Any) -> None:
        """Handle one message; a malformed one is counted and refused, never a crash."""
        v = self.v
        v.reply_to = (msg.get_srcSystem(), msg.get_srcComponent())
        try:
            self._handle(msg)
        except Exception as exc:  # a bad field must not stop the world
            self.ep.bad_count += 1
            c = cmd_from(msg)
            if c is not None:
                v.ack(c.command, mav.MAV_RESULT_FAILED)
            v.statustext(mav.MAV_SEVERITY_WARNING, f"bad {msg.get_type()}: {exc}"[:50])

    def _handle(self, msg: Any) -> None:
        kind = msg.get_type()
        target = getattr(msg, "target_system", None)
        if target not in (None, 0, self.v.cfg.system_id):
            return
        if kind == "HEARTBEAT":
            # a GCS or companion (anything that is not an autopilot) says it is alive
            if msg.autopilot == mav.MAV_AUTOPILOT_INVALID or msg.type == mav.MAV_TYPE_GCS:
                self.v.last_gcs_heartbeat_s = self.v.t_s
            return
        if kind == "PARAM_REQUEST_READ":
            self.param_read(msg)
        elif kind == "PARAM_REQUEST_LIST":
            for i, name in enumerate(self.v.params):
                self.param_value(name, i)
        elif kind == "PARAM_SET":
            name = _pname(msg.param_id)
            value = self.decode_param(name, msg.param_value)
            if self.v.set_param(name, value):
                self.param_value(name)
        elif kind in ("COMMAND_LONG", "COMMAND_INT"):
            c = cmd_from(msg)
            assert c is not None
            if c.command == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
                self.v.ack(c.command, self.set_interval(ip(c.p1), c.p2))
            elif c.command == mav.MAV_CMD_REQUEST_MESSAGE:
                self.v.ack(c.command, mav.MAV_RESULT_ACCEPTED if self.send_one(ip(c.p1))
                           else mav.MAV_RESULT_FAILED)
            elif c.command == mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
                self.v.ack(c.command, mav.MAV_RESULT_ACCEPTED)
                self.send_one(mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
            elif c.command == mav.MAV_CMD_GET_HOME_POSITION:
                self.v.ack(c.command, mav.MAV_RESULT_ACCEPTED)
                self.send_one(mav.MAVLINK_MSG_ID_HOME_POSITION)
            else:
                self.v.p.handle(self.v, msg)
        elif kind == "REQUEST_DATA_STREAM":
            pass  # legacy stream requests: the default rates already apply
        else:
            self.v.p.handle(self.v, msg)

    def set_interval(self, msg_id: int, interval_us: float) -> int:
        return int(self._set_interval(msg_id, interval_us))

    def _set_interval(self, msg_id: int, interval_us: float) -> Any:
        name = _ID_TO_NAME.get(msg_id)
        if name is None or name not in self.rates or not math.isfinite(interval_us):
            return mav.MAV_RESULT_FAILED
        if interval_us < 0:
            self.rates[name] = 0.0
        elif interval_us == 0:
            self.rates[name] = DEFAULT_RATES_HZ[name]
        else:
            self.rates[name] = min(1e6 / interval_us, 50.0)
        self._next[name] = self.v.t_s
        self._due = min(self._due, self.v.t_s)
        return mav.MAV_RESULT_ACCEPTED

    def decode_param(self, name: str, value: float) -> float:
        if name in self.int_params:
            return float(struct.unpack("<i", struct.pack("<f", value))[0])
        return float(value)

    def param_value(self, name: str, index: int | None = None) -> None:
        names = list(self.v.params)
        idx = names.index(name) if index is None else index
        value = self.v.params[name]
        if name in self.int_params:  # PX4: integers travel byte-wise in the float field
            fv = struct.unpack("<f", struct.pack("<i", int(value)))[0]
            ptype = mav.MAV_PARAM_TYPE_INT32
        else:
            fv, ptype = value, mav.MAV_PARAM_TYPE_REAL32
        self.ep.send("PARAM_VALUE", param_id=name.encode(), param_value=fv, param_type=ptype,
                     param_count=len(names), param_index=idx)

    def param_read(self, msg: Any) -> None:
        names = list(self.v.params)
        if msg.param_index >= 0:
            if msg.param_index < len(names):
                self.param_value(names[msg.param_index], msg.param_index)
            return
        name = _pname(msg.param_id)
        if name in self.v.params:
            self.param_value(name)
        # unknown names get no answer, as on ArduPilot and PX4

    # --- outgoing -------------------------------------------------------------------------------
    def flush(self) -> None:
        ob = self.v.outbox
        while ob:
            name, fields = ob.popleft()
            self.ep.send(name, **fields)

    def tick(self, t_s: float) -> None:
        self.flush()
        if t_s < self._due:
            return
        for name, rate in self.rates.items():
            if rate <= 0.0 or t_s < self._next[name]:
                continue
            self._next[name] = max(self._next[name] + 1.0 / rate, t_s)
            self.send_one(_MSG_IDS[name])
        self._due = min((self._next[n] for n, r in self.rates.items() if r > 0), default=1e18)

    def send_one(self, msg_id: int) -> bool:
        name = _ID_TO_NAME.get(msg_id)
        if name is None:
            return False
        v = self.v
        st = v.state()
        boot_ms = int(v.t_s * 1000.0) & 0xFFFFFFFF
        ep = self.ep
        if name == "HEARTBEAT":
            typ, ap, base, custom, status = v.p.heartbeat(v)
            ep.send("HEARTBEAT", type=typ, autopilot=ap, base_mode=base, custom_mode=custom,
                    system_status=status)
        elif name == "SYSTEM_TIME":
            ep.send("SYSTEM_TIME", time_unix_usec=int((self.epoch_unix_s + v.t_s) * 1e6),
                    time_boot_ms=boot_ms)
        elif name == "GLOBAL_POSITION_INT":
            ep.send("GLOBAL_POSITION_INT", time_boot_ms=boot_ms,
                    lat=int(round(st.lat_deg * 1e7)), lon=int(round(st.lon_deg * 1e7)),
                    alt=int(round(st.alt_amsl_m * 1000)),
                    relative_alt=int(round((st.alt_amsl_m - v.home_alt_amsl_m) * 1000)),
                    vx=_i16(st.v_north_m_s * 100), vy=_i16(st.v_east_m_s * 100),
                    vz=_i16(st.v_down_m_s * 100),
                    hdg=int(round(math.degrees(st.yaw_rad) * 100)) % 36000)
        elif name == "ATTITUDE":
            ep.send("ATTITUDE", time_boot_ms=boot_ms, roll=st.roll_rad, pitch=st.pitch_rad,
                    yaw=st.yaw_rad, rollspeed=st.p_rad_s, pitchspeed=st.q_rad_s,
                    yawspeed=st.r_rad_s)
        elif name == "VFR_HUD":
            ep.send("VFR_HUD", airspeed=st.airspeed_m_s, groundspeed=st.groundspeed_m_s,
                    heading=int(round(math.degrees(st.yaw_rad))) % 360,
                    throttle=int(round(st.throttle * 100)), alt=st.alt_amsl_m,
                    climb=st.climb_m_s)
        elif name == "SYS_STATUS":
            health = _SENSORS
            present = _SENSORS | mav.MAV_SYS_STATUS_PREARM_CHECK
            if v.booted():
                health |= mav.MAV_SYS_STATUS_PREARM_CHECK
            else:
                health &= ~mav.MAV_SYS_STATUS_AHRS
            ep.send("SYS_STATUS", onboard_control_sensors_present=present,
                    onboard_control_sensors_enabled=present,
                    onboard_control_sensors_health=health, load=250, voltage_battery=16000,
                    current_battery=int(st.throttle * 3000), battery_remaining=90,
                    drop_rate_comm=0, errors_comm=0, errors_count1=0, errors_count2=0,
                    errors_count3=0, errors_count4=0)
        elif name == "GPS_RAW_INT":
            ep.send("GPS_RAW_INT", time_usec=int(v.t_s * 1e6), fix_type=3 if v.booted() else 1,
                    lat=int(round(st.lat_deg * 1e7)), lon=int(round(st.lon_deg * 1e7)),
                    alt=int(round(st.alt_amsl_m * 1000)), eph=80, epv=120,
                    vel=int(st.groundspeed_m_s * 100),
                    cog=int(round(math.degrees(st.course_rad) * 100)) % 36000,
                    satellites_visible=14)
        elif name == "EXTENDED_SYS_STATE":
            landed = mav.MAV_LANDED_STATE_IN_AIR if v.flying else mav.MAV_LANDED_STATE_ON_GROUND
            if getattr(v.p, "taking_off", lambda _v: False)(v):
                landed = mav.MAV_LANDED_STATE_TAKEOFF
            ep.send("EXTENDED_SYS_STATE", vtol_state=mav.MAV_VTOL_STATE_FW, landed_state=landed)
        elif name == "HOME_POSITION":
            if not v.booted():
                return True
            h = v.cfg.home
            ep.send("HOME_POSITION", latitude=int(round(h[0] * 1e7)),
                    longitude=int(round(h[1] * 1e7)), altitude=int(round(h[2] * 1000)),
                    x=0.0, y=0.0, z=0.0, q=[1.0, 0.0, 0.0, 0.0], approach_x=0.0,
                    approach_y=0.0, approach_z=0.0, time_usec=int(v.t_s * 1e6))
        elif name == "AUTOPILOT_VERSION":
            ver = getattr(v.p, "VERSION", (4, 6, 0))
            ep.send("AUTOPILOT_VERSION", capabilities=_CAPS,
                    flight_sw_version=(ver[0] << 24) | (ver[1] << 16) | (ver[2] << 8) | 255,
                    middleware_sw_version=0, os_sw_version=0, board_version=0,
                    flight_custom_version=[0] * 8, middleware_custom_version=[0] * 8,
                    os_custom_version=[0] * 8, vendor_id=0, product_id=0,
                    uid=v.cfg.system_id)
        else:
            return False
        return True


def _sign(m: Any, key: bytes | None) -> None:
    """Sign outgoing and require signed incoming (as ArduPilot does once a key is set;
    unsigned RADIO_STATUS is still accepted, as there)."""
    if key is None:
        return
    from companion.signing import SigningConfig, allow_unsigned

    cfg = SigningConfig(key)  # validates the length
    m.signing.secret_key = cfg.key
    m.signing.sign_outgoing = True
    m.signing.allow_unsigned_callback = allow_unsigned(True)
    m.signing.link_id = 0
    m.signing.timestamp = max(0, int((time.time() - 1420070400) * 1e5))


def _pname(pid: Any) -> str:
    if isinstance(pid, bytes):
        pid = pid.decode("ascii", "replace")
    return str(pid).rstrip("\x00")


def _i16(x: float) -> int:
    return max(-32768, min(32767, int(round(x))))
