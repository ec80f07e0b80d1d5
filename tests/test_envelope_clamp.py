"""The last-step envelope clamp: whatever produced a command (huge, negative, NaN, inf), what
reaches the autopilot is inside params.envelope, or nothing is sent.

Three kinds of test: (1) a structural check that only the adapters send guidance and that
they all go through :class:`companion.adapters.base.Envelope`; (2) one test per limit over
REAL pymavlink on 127.0.0.1 UDP to a capture autopilot (what is on the wire); (3) a
property test (hypothesis) over sequences of absurd commands AND states through every
adapter method, checking every value handed to the port.
"""

from __future__ import annotations

import ast
import contextlib
import math
import struct
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink import mavutil

from companion.adapters import ArduPlaneAdapter, CommandRefused, Px4Adapter
from companion.adapters.base import quaternion_to_euler
from companion.clock import ManualClock
from companion.datatypes import GuidanceCommand, VehicleState
from companion.mavlink_link import MavlinkLink, parse_connection
from companion.mavlink_telemetry import px4_custom_mode
from companion.params import Params
from tests._companion_peer import ORIGIN, ScriptedAutopilot, free_udp_port

mav = mavutil.mavlink
G = 9.80665
ABSURD = [1e9, -1e9, math.inf, -math.inf, math.nan]
EPS = 1e-6
ROOT = Path(__file__).resolve().parent.parent


# --- 1. one clamp, at the last step -----------------------------------------------------------
SEND_METHODS = {"command_int", "command_long", "set_attitude_target",
                "set_position_target_global_int"}


def test_only_the_adapters_send_guidance_and_they_clamp_through_envelope():
    """No module outside companion/adapters/ calls a guidance-carrying send (mavlink_link
    defines them and sends only SET_MESSAGE_INTERVAL); every adapter builds an Envelope."""
    offenders = []
    for path in sorted((ROOT / "companion").rglob("*.py")):
        rel = path.relative_to(ROOT).as_posix()
        if rel.startswith("companion/adapters/"):
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) \
                    and node.func.attr in SEND_METHODS:
                args = [ast.unparse(a) for a in node.args[:1]]
                if rel == "companion/mavlink_link.py" and args == ["mav.MAV_CMD_SET_MESSAGE_INTERVAL"]:
                    continue
                offenders.append(f"{rel}:{node.lineno} {ast.unparse(node)[:60]}")
    assert offenders == []
    for name in ("ardupilot.py", "px4.py"):
        src = (ROOT / "companion" / "adapters" / name).read_text()
        assert "self.envelope = Envelope(params.envelope)" in src
        # no second clamp on the envelope's limits anywhere else in the adapter
        assert "bank_max_deg" not in src and "climb_max_m_s" not in src \
            and "airspeed_max_m_s" not in src


# --- 2. over the wire -------------------------------------------------------------------------
def _state(z: float = 100.0, v: float = 20.0) -> VehicleState:
    return VehicleState(10.0, 0.0, 0.0, z, 0.0, 0.0, v, 0.0, mode="GUIDED", armed=True)


class Wire:
    """A real MavlinkLink talking UDP to a ScriptedAutopilot capture peer."""

    def __init__(self, peer: ScriptedAutopilot, link: MavlinkLink, clock: ManualClock) -> None:
        self.peer, self.link, self.clock = peer, link, clock

    def captured(self, kind: str, timeout_s: float = 0.12) -> list[Any]:
        self.peer.poll(timeout_s)
        return self.peer.of_type(kind)

    def clear(self) -> None:
        self.peer.poll(0.05)
        with self.peer._lock:
            self.peer.received.clear()


def _connect(autopilot: int, custom_mode: int):
    port = free_udp_port()
    clock = ManualClock(10.0)
    peer = ScriptedAutopilot(port).__enter__()
    peer.st.autopilot, peer.st.custom_mode = autopilot, custom_mode
    link = MavlinkLink(parse_connection(f"udpout:127.0.0.1:{port}"), clock=clock,
                       origin=ORIGIN, silence_clock=clock).__enter__()
    peer.wait_connected()
    for _ in range(50):
        peer.send_telemetry()
        link.pump(blocking_s=0.02)
        if link.state() is not None:
            break
    assert link.state() is not None
    return peer, link, clock


@pytest.fixture(scope="module")
def ap_wire():
    peer, link, clock = _connect(mav.MAV_AUTOPILOT_ARDUPILOTMEGA, 15)
    yield Wire(peer, link, clock)
    link.__exit__()
    peer.__exit__()


@pytest.fixture(scope="module")
def px4_wire():
    peer, link, clock = _connect(mav.MAV_AUTOPILOT_PX4, px4_custom_mode(6))
    yield Wire(peer, link, clock)
    link.__exit__()
    peer.__exit__()


def _cmd(**kw: float) -> GuidanceCommand:
    base = dict(airspeed_m_s=20.0, turn_rate_rad_s=0.0, path_angle_rate_rad_s=0.0,
                climb_rate_m_s=0.0)
    base.update(kw)
    return GuidanceCommand(**base)


def _send(adapter: Any, cmd: GuidanceCommand, state: VehicleState, now: float) -> bool:
    try:
        adapter.command(cmd, state, now)
    except CommandRefused:
        return False
    return True


@pytest.mark.parametrize("value", ABSURD)
def test_ardupilot_speed_on_the_wire(ap_wire, params: Params, value):
    env = params.envelope
    ap_wire.clear()
    ad = ArduPlaneAdapter(ap_wire.link, params, ORIGIN)
    ok = _send(ad, _cmd(airspeed_m_s=value), _state(), 10.0)
    speeds = [c for c in ap_wire.captured("COMMAND_INT")
              if c.command == mav.MAV_CMD_GUIDED_CHANGE_SPEED]
    if not math.isfinite(value):  # non-finite: refused, nothing sent (base.py contract)
        assert not ok and speeds == [] and ap_wire.captured("SET_ATTITUDE_TARGET") == []
        return
    expect = env.airspeed_max_m_s if value > 0 else env.airspeed_min_m_s
    assert ok and len(speeds) == 1 and speeds[0].param2 == pytest.approx(expect)
    assert "airspeed" in ad.envelope.clamp_counts


@pytest.mark.parametrize("value", ABSURD)
@pytest.mark.parametrize("turn", ["roll", "heading"])
def test_ardupilot_bank_on_the_wire(ap_wire, params: Params, value, turn):
    lim = math.radians(params.envelope.bank_max_deg)
    ap_wire.clear()
    ad = ArduPlaneAdapter(ap_wire.link, params, ORIGIN, turn=turn)
    ok = _send(ad, _cmd(turn_rate_rad_s=value), _state(), 10.0)
    att = ap_wire.captured("SET_ATTITUDE_TARGET")
    hdg = [c for c in ap_wire.peer.of_type("COMMAND_INT")
           if c.command == mav.MAV_CMD_GUIDED_CHANGE_HEADING]
    if not math.isfinite(value):  # non-finite: refused, nothing sent (base.py contract)
        assert not ok and att == [] and hdg == []
        return
    assert ok
    if turn == "roll":
        (a,) = att
        roll = quaternion_to_euler(tuple(a.q))[0]
        # CCW course rate (positive) = left wing down (negative roll), at the limit
        assert roll == pytest.approx(-math.copysign(lim, value), abs=1e-5)
    else:
        (h,) = hdg
        assert h.param3 == pytest.approx(G * math.tan(lim), rel=1e-5)  # lateral accel limit
        assert math.isfinite(h.param2) and 0.0 <= h.param2 < 360.0


@pytest.mark.parametrize("value", ABSURD)
@pytest.mark.parametrize("climb", ["altitude", "pitch"])
def test_ardupilot_climb_and_sink_on_the_wire(ap_wire, params: Params, value, climb):
    env = params.envelope
    ap_wire.clear()
    ad = ArduPlaneAdapter(ap_wire.link, params, ORIGIN, climb=climb)
    lead = ad.altitude_lead_s
    ok = _send(ad, _cmd(climb_rate_m_s=value), _state(z=100.0), 10.0)
    alts = [c for c in ap_wire.captured("COMMAND_INT")
            if c.command == mav.MAV_CMD_GUIDED_CHANGE_ALTITUDE]
    att = ap_wire.peer.of_type("SET_ATTITUDE_TARGET")
    if not math.isfinite(value):  # non-finite: refused, nothing sent (base.py contract)
        assert not ok and alts == [] and att == []
        return
    assert ok
    if climb == "altitude":
        (a,) = alts
        dz = a.z - ORIGIN.alt_m - 100.0
        assert dz == pytest.approx(env.climb_max_m_s * lead if value > 0
                                   else -env.sink_max_m_s * lead, abs=1e-3)
    else:
        pitch = quaternion_to_euler(tuple(att[-1].q))[1]
        up = math.asin(env.climb_max_m_s / 20.0)
        down = math.asin(env.sink_max_m_s / 20.0)
        # climb: at the limit (the +trim is clamped off); sink: the clamped sink rate + trim
        assert pitch == pytest.approx(up if value > 0 else -down + ad.pitch_trim_rad, abs=1e-5)


@pytest.mark.parametrize("value", ABSURD)
@pytest.mark.parametrize("field", ["turn_rate_rad_s", "climb_rate_m_s", "airspeed_m_s"])
def test_px4_attitude_thrust_on_the_wire(px4_wire, params: Params, value, field):
    env = params.envelope
    px4_wire.clear()
    ad = Px4Adapter(px4_wire.link, params, ORIGIN)
    ok = _send(ad, _cmd(**{field: value}), _state(), 10.0)
    att = px4_wire.captured("SET_ATTITUDE_TARGET")
    if not math.isfinite(value):  # non-finite: refused, nothing sent (base.py contract)
        assert not ok and att == []
        return
    (a,) = att
    roll, pitch, _ = quaternion_to_euler(tuple(a.q))
    assert a.type_mask == 0x07 and 0.0 <= a.thrust <= 1.0
    assert abs(roll) <= math.radians(env.bank_max_deg) + EPS
    assert -math.asin(env.sink_max_m_s / 20.0) - EPS <= pitch \
        <= math.asin(env.climb_max_m_s / 20.0) + EPS
    if field == "turn_rate_rad_s":
        assert abs(roll) == pytest.approx(math.radians(env.bank_max_deg), abs=1e-5)
    if field == "climb_rate_m_s":  # the clamped climb's path angle + the level trim, clamped
        up, down = math.asin(env.climb_max_m_s / 20.0), math.asin(env.sink_max_m_s / 20.0)
        expect = min(max((up if value > 0 else -down) + ad.pitch_trim_rad, -down), up)
        assert pitch == pytest.approx(expect, abs=1e-5)
    if field == "airspeed_m_s":  # PX4 takes no airspeed: the speed loop aims at the clamp
        assert a.thrust == (1.0 if value > 0 else 0.0) or "airspeed" in ad.envelope.clamp_counts


@pytest.mark.parametrize("value", ABSURD)
def test_px4_position_velocity_on_the_wire(px4_wire, params: Params, value):
    env = params.envelope
    px4_wire.clear()
    ad = Px4Adapter(px4_wire.link, params, ORIGIN, method="position")
    # a plan whose speed and climb are absurd (value m/s east and up)
    plan = tuple((10.0 + 0.5 * k, value * 0.5 * k if k else 0.0, 0.0,
                  100.0 + (value * 0.5 * k if k else 0.0)) for k in range(4))
    try:
        ad.command(_cmd(), _state(), 10.0, plan)
        ok = True
    except CommandRefused:
        ok = False
    pos = px4_wire.captured("SET_POSITION_TARGET_GLOBAL_INT")
    if not math.isfinite(value) or abs(value) * 0.5 * 3 > 1e6:
        assert not ok and pos == []  # no infinite or far-away setpoint ever leaves
        return
    (p,) = pos
    assert math.hypot(p.vx, p.vy) <= env.airspeed_max_m_s + 1e-3
    assert -env.climb_max_m_s - 1e-3 <= -p.vz <= env.sink_max_m_s + 1e-3


def test_px4_bad_state_in_stream_sends_nothing_and_does_not_poison(px4_wire, params):
    """A NaN airspeed between solves: nothing sent that stream, and the next one is sane."""
    px4_wire.clear()
    ad = Px4Adapter(px4_wire.link, params, ORIGIN)
    assert _send(ad, _cmd(), _state(), 10.0)
    bad = VehicleState(10.1, 0.0, 0.0, 100.0, 0.0, 0.0, math.nan, math.nan)
    assert ad.stream(bad, 10.15) == [] and ad.refused == 1
    assert len(ad.stream(_state(), 10.3)) == 1
    att = px4_wire.captured("SET_ATTITUDE_TARGET")
    assert len(att) == 2 and all(math.isfinite(v) for a in att for v in (*a.q, a.thrust))


# --- 3. property: any sequence, every value on the port is inside the envelope ----------------
class CheckingPort:
    """Boundary fake for the property test: checks every value handed to it (the wire test
    above shows the same values go out unchanged). Floats must also fit MAVLink's float32."""

    def __init__(self, p: Params, state_z: list[float]) -> None:
        self.p = p
        self.z = state_z
        self.sent = 0

    @staticmethod
    def _f32(*vals: float) -> None:
        for v in vals:
            assert math.isfinite(v)
            struct.pack("<f", v)  # raises OverflowError when it does not fit

    def command_int(self, command, frame, p1=0.0, p2=0.0, p3=0.0, p4=0.0, x=0, y=0, z=0.0):
        env, lead = self.p.envelope, self.p.companion.ardupilot_altitude_lead_s
        self._f32(p1, p2, p3, p4, z)
        assert -2**31 <= x < 2**31 and -2**31 <= y < 2**31
        if command == mav.MAV_CMD_GUIDED_CHANGE_SPEED:
            assert env.airspeed_min_m_s <= p2 <= env.airspeed_max_m_s
        elif command == mav.MAV_CMD_GUIDED_CHANGE_ALTITUDE:
            dz = z - ORIGIN.alt_m - self.z[0]
            assert -env.sink_max_m_s * lead - 1e-3 <= dz <= env.climb_max_m_s * lead + 1e-3
        elif command == mav.MAV_CMD_GUIDED_CHANGE_HEADING:
            assert 0.0 <= p2 < 360.0
            assert 0.0 <= p3 <= G * math.tan(math.radians(env.bank_max_deg)) + EPS
        self.sent += 1
        return True

    def command_long(self, command, *params):
        self._f32(*params)
        self.sent += 1
        return True

    def set_attitude_target(self, type_mask, q, thrust=0.0):
        env = self.p.envelope
        self._f32(*q, thrust)
        roll, pitch, _ = quaternion_to_euler(q)
        assert abs(roll) <= math.radians(env.bank_max_deg) + EPS
        vmin = env.airspeed_min_m_s
        assert -math.asin(min(1.0, env.sink_max_m_s / vmin)) - EPS <= pitch \
            <= math.asin(min(1.0, env.climb_max_m_s / vmin)) + EPS
        assert 0.0 <= thrust <= 1.0
        self.sent += 1
        return True

    def set_position_target_global_int(self, type_mask, lat_e7, lon_e7, alt_m, vel_ned):
        env = self.p.envelope
        self._f32(alt_m, *vel_ned)
        assert abs(lat_e7) <= 900_000_000 and abs(lon_e7) <= 1_800_000_000
        if type_mask & 0b111000 == 0:  # velocity used
            assert math.hypot(vel_ned[0], vel_ned[1]) <= env.airspeed_max_m_s + 1e-6
            assert -env.climb_max_m_s - 1e-6 <= -vel_ned[2] <= env.sink_max_m_s + 1e-6
        self.sent += 1
        return True


absurd = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, 1e-300, 1e300, -1e300, math.nan, math.inf, -math.inf]),
    st.floats(-50.0, 50.0),
)
step = st.tuples(absurd, absurd, absurd, absurd,  # command v, w, w_gamma, climb
                 absurd, absurd, absurd, absurd, absurd,  # state z, v, chi, turn rate, x
                 st.booleans(), st.floats(0.0, 3.0))  # a plan?  dt to the next step
CONFIGS = ["ardupilot/roll/altitude", "ardupilot/heading/pitch", "ardupilot/roll/pitch",
           "px4/attitude", "px4/position"]


@settings(max_examples=700, deadline=None, suppress_health_check=list(HealthCheck))
@given(seq=st.lists(step, min_size=1, max_size=8), config=st.sampled_from(CONFIGS))
def test_property_nothing_outside_the_envelope_ever_reaches_the_port(params, seq, config):
    zbox = [0.0]
    port = CheckingPort(params, zbox)
    parts = config.split("/")
    ad: Any
    if parts[0] == "ardupilot":
        ad = ArduPlaneAdapter(port, params, ORIGIN, turn=parts[1], climb=parts[2])
    else:
        ad = Px4Adapter(port, params, ORIGIN, method=parts[1])
    now = 10.0
    for v, w, wg, c, z, sv, chi, tr, x, with_plan, dt in seq:
        s = VehicleState(now, x, 0.0, z, chi, 0.0, sv, tr, mode="GUIDED", armed=True)
        zbox[0] = z
        plan = tuple((now + 0.5 * k, x + 20.0 * k, 0.0, z + c * 0.5 * k)
                     for k in range(4)) if with_plan else ()
        with contextlib.suppress(CommandRefused):
            ad.command(GuidanceCommand(v, w, wg, c), s, now, plan)
        now += dt
        with contextlib.suppress(CommandRefused):
            ad.stream(s, now)
        now += 0.1
        if parts[0] == "px4":  # the priming hold takes the measured bank and path angle
            with contextlib.suppress(CommandRefused):
                ad.prime(replace(s, mode="AUTO.LOITER", bank_rad=tr, gamma_rad=wg), now)
            now += 0.1
