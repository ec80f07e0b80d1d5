"""PX4 offboard adapter: attitude+thrust stream with its own speed loop, position+velocity
option, priming, hold, stall guard, envelope, the bank slew after (re-)engagement."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
from pymavlink import mavutil

from companion.adapters import CommandRefused, Px4Adapter
from companion.adapters.base import quaternion_to_euler
from companion.adapters.px4 import load_factor, trim_pitch
from companion.datatypes import GuidanceCommand, Orbit, VehicleState
from companion.frames import GeoOrigin
from sim.autopilot.core import VehicleConfig
from sim.world import World
from tests._companion_peer import ORIGIN
from tests.emulator_link import Link
from tests.test_adapter_ardupilot import RecordingPort, state

mav = mavutil.mavlink


def px4_state(**kw):
    kw.setdefault("mode", "OFFBOARD")
    return state(**kw)


def test_streams_attitude_and_thrust_at_the_set_rate(params):
    port = RecordingPort()
    ad = Px4Adapter(port, params, ORIGIN, stream_hz=10.0)
    ad.command(GuidanceCommand(20.0, 0.2, 0.0, 0.0), px4_state(), 10.0)
    t = 10.0
    while t < 10.5 - 1e-9:
        t += 0.02
        ad.stream(px4_state(), t)
    att = port.of("attitude")
    assert 5 <= len(att) <= 6  # 10 Hz between 2 Hz solves
    assert all(a[1] == 0x07 for a in att)
    roll = quaternion_to_euler(att[0][2])[0]
    assert roll == pytest.approx(-math.atan(20.0 * 0.2 / 9.80665), abs=1e-6)
    assert all(0.0 <= a[3] <= 1.0 for a in att)


def test_speed_loop_raises_thrust_when_slow_and_stall_guard(params):
    port = RecordingPort()
    ad = Px4Adapter(port, params, ORIGIN)
    ad.command(GuidanceCommand(22.0, 0.0, 0.0, 0.0), px4_state(airspeed_m_s=22.0), 10.0)
    port2 = RecordingPort()
    ad2 = Px4Adapter(port2, params, ORIGIN)
    ad2.command(GuidanceCommand(22.0, 0.0, 0.0, 0.0), px4_state(airspeed_m_s=16.0), 10.0)
    assert port2.of("attitude")[0][3] > port.of("attitude")[0][3]
    port3 = RecordingPort()
    ad3 = Px4Adapter(port3, params, ORIGIN)
    ad3.command(GuidanceCommand(20.0, 0.0, 0.0, 4.0), px4_state(airspeed_m_s=9.0), 10.0)
    (a,) = port3.of("attitude")
    assert a[3] == 1.0 and quaternion_to_euler(a[2])[1] <= 0.0  # nose down, full throttle


def test_stream_stops_without_fresh_commands(params):
    port = RecordingPort()
    ad = Px4Adapter(port, params, ORIGIN)
    ad.command(GuidanceCommand(20.0, 0.0, 0.0, 0.0), px4_state(), 10.0)
    assert ad.stream(px4_state(), 12.5) == []  # 2.5 s without a command: PX4 fails safe
    assert ad.stream(px4_state(), 12.7) == []


def test_position_velocity_option_follows_the_plan(params):
    port = RecordingPort()
    ad = Px4Adapter(port, params, ORIGIN, method="position", lookahead_s=1.0)
    plan = tuple((10.0 + 0.5 * k, 20.0 * 0.5 * k, 0.0, 80.0 + 0.5 * k) for k in range(7))
    ad.command(GuidanceCommand(20.0, 0.0, 0.0, 1.0), px4_state(), 10.0, plan)
    (p,) = port.of("position")
    assert p[1] == 64 | 128 | 256 | 1024 | 2048
    lat, lon, _ = ORIGIN.enu_to_mavlink((20.0, 0.0, 81.0))
    assert abs(p[2] - lat) <= 2 and abs(p[3] - lon) <= 2
    assert p[4] == pytest.approx(81.0, abs=0.01)
    vn, ve, vd = p[5]
    assert ve == pytest.approx(20.0) and vn == pytest.approx(0.0, abs=1e-9)
    assert vd == pytest.approx(-1.0)


def test_prime_holds_the_aircraft_s_attitude_until_offboard_then_a_latched_point(params):
    port = RecordingPort()
    ad = Px4Adapter(port, params, ORIGIN)
    hold = px4_state(mode="AUTO.LOITER", bank_rad=-0.7, gamma_rad=0.05, airspeed_m_s=18.0)
    (s,) = ad.prime(hold, 1.0)
    (a,) = port.of("attitude")
    assert port.of("position") == [] and a[1] == 0x07  # attitude + thrust, not a point
    roll, pitch, _ = quaternion_to_euler(a[2])
    assert roll == pytest.approx(-0.7, abs=1e-6)  # the measured bank: the switch changes nothing
    assert pitch == pytest.approx(0.05 + trim_pitch(-0.006, 0.078, 20.0, 18.0, -0.7), abs=1e-6)
    assert 0.0 < a[3] < 1.0 and s.values["prime"] == 1.0
    assert ad.prime(replace(hold, bank_rad=0.2), 1.05) == []  # the stream rate holds
    ad.prime(replace(hold, bank_rad=0.2), 1.1)
    assert quaternion_to_euler(port.of("attitude")[-1][2])[0] == pytest.approx(0.2, abs=1e-6)
    ad.prime(replace(hold, bank_rad=1.2), 1.2)  # beyond the envelope: clamped
    roll = quaternion_to_euler(port.of("attitude")[-1][2])[0]
    assert roll == pytest.approx(math.radians(params.envelope.bank_max_deg), abs=1e-6)
    ad.prime(replace(hold, bank_rad=math.nan, gamma_rad=math.inf), 1.3)  # unknown: level
    roll, pitch, _ = quaternion_to_euler(port.of("attitude")[-1][2])
    assert roll == pytest.approx(0.0, abs=1e-9) and math.isfinite(pitch)
    for k, bad in enumerate(({"airspeed_m_s": math.nan}, {"chi_rad": math.inf})):
        n_att = len(port.of("attitude"))
        with pytest.raises(CommandRefused):
            ad.prime(replace(hold, **bad), 1.4 + 0.1 * k)
        assert len(port.of("attitude")) == n_att  # nothing sent
    assert ad.refused == 2
    # in OFFBOARD without a command (no track yet): a point latched where it first was
    ad.prime(px4_state(x_m=5.0), 2.0)
    ad.prime(px4_state(x_m=60.0), 2.1)
    ps = port.of("position")
    assert len(ps) == 2 and ps[0][1] & 8 and ps[0][1] & 16 and ps[0][1] & 32  # position only
    assert ps[0][2:4] == ps[1][2:4] == ORIGIN.enu_to_mavlink((5.0, 0.0, 80.0))[:2]
    ad.prime(hold, 2.2)  # out of OFFBOARD again: attitude, and the next wait latches afresh
    ad.prime(px4_state(x_m=60.0), 2.3)
    assert port.of("position")[-1][2:4] == ORIGIN.enu_to_mavlink((60.0, 0.0, 80.0))[:2]


def test_prime_hold_release_and_refusals(params):
    port = RecordingPort()
    ad = Px4Adapter(port, params, ORIGIN)
    ad.hold(Orbit(10.0, 20.0, 90.0, 45.0), px4_state(), 2.0)
    assert port.of("command_int", mav.MAV_CMD_DO_REPOSITION) == []  # PX4: no direction in it
    (orb,) = port.of("command_int", mav.MAV_CMD_DO_ORBIT)
    (mode,) = port.of("command_long", mav.MAV_CMD_DO_SET_MODE)
    assert orb[2] == mav.MAV_FRAME_GLOBAL and orb[3] == -45.0  # r_d, counter-clockwise
    assert (orb[7], orb[8]) == ORIGIN.enu_to_mavlink((10.0, 20.0, 90.0))[:2]
    assert orb[9] == pytest.approx(ORIGIN.alt_m + 90.0)  # AMSL in MAV_FRAME_GLOBAL
    assert mode[2:5] == (1.0, 4.0, 3.0)  # AUTO.LOITER = PX4 Hold
    assert ad.stream(px4_state(), 2.1) == []
    with pytest.raises(CommandRefused):
        ad.command(GuidanceCommand(20.0, math.inf, 0.0, 0.0), px4_state(), 3.0)
    with pytest.raises(CommandRefused):
        ad.command(GuidanceCommand(20.0, 0.0, 0.0, 0.0), px4_state(), 3.0,
                   ((3.0, math.nan, 0.0, 0.0),))
    assert ad.refused == 2
    with pytest.raises(ValueError, match="COM_OF_LOSS_T"):
        Px4Adapter(port, params, ORIGIN, stream_hz=2.0)


def _att(port):
    """(roll, pitch, thrust) of every attitude setpoint sent."""
    return [(*quaternion_to_euler(a[2])[:2], a[3]) for a in port.of("attitude")]


def test_trim_pitch_grows_with_load_factor_over_speed_squared():
    # relay_uav in JSBSim (level and 50 deg bank, measured by TECS trims): pitch - gamma
    assert trim_pitch(-0.006, 0.078, 20.0, 20.0, 0.0) == pytest.approx(-0.006)
    assert trim_pitch(-0.006, 0.078, 20.0, 13.0, 0.0) == pytest.approx(0.100, abs=0.01)
    assert trim_pitch(-0.006, 0.078, 20.0, 13.0, math.radians(50)) == pytest.approx(0.132, abs=0.01)
    assert trim_pitch(-0.006, 0.078, 20.0, 20.0, math.radians(50)) == pytest.approx(0.024, abs=0.01)
    assert trim_pitch(-0.006, 0.078, 20.0, 25.0, 0.0) == pytest.approx(-0.034, abs=0.01)
    assert load_factor(0.0) == 1.0 and load_factor(math.radians(60)) == pytest.approx(2.0)
    assert load_factor(math.pi / 2) == 4.0  # capped, never a division by zero


def test_pitch_holds_the_angle_of_attack_a_slow_banked_plane_needs(params):
    w = 9.80665 * math.tan(math.radians(45.0)) / 14.0  # 45 deg at 14 m/s
    pitches = {}
    for name, v, turn in (("trim", 20.0, 0.0), ("slow", 14.0, 0.0), ("slow_banked", 14.0, w)):
        port = RecordingPort()
        ad = Px4Adapter(port, params, ORIGIN)
        ad.command(GuidanceCommand(v, turn, 0.0, 0.0), px4_state(airspeed_m_s=v), 10.0)
        pitches[name] = _att(port)[0][1]
    assert pitches["trim"] == pytest.approx(ad.pitch_trim_rad, abs=1e-6)
    assert pitches["slow_banked"] > pitches["slow"] > pitches["trim"] + 0.05


def test_speed_aimed_at_stays_above_stall_times_root_load_factor(params):
    port = RecordingPort()
    ad = Px4Adapter(port, params, ORIGIN)
    ad.command(GuidanceCommand(10.0, 0.6, 0.0, 0.0), px4_state(airspeed_m_s=15.0), 10.0)
    (sent,) = ad.command(GuidanceCommand(10.0, 0.6, 0.0, 0.0), px4_state(airspeed_m_s=15.0), 10.5)
    roll = sent.values["roll_rad"]
    floor = params.envelope.airspeed_min_m_s / math.sqrt(math.cos(roll))
    assert sent.values["airspeed_cmd_m_s"] == pytest.approx(floor)
    assert "turn_min_airspeed" in sent.clamped and floor > params.envelope.airspeed_min_m_s + 1
    fresh = Px4Adapter(RecordingPort(), params, ORIGIN)
    (level,) = fresh.command(GuidanceCommand(10.0, 0.0, 0.0, 0.0), px4_state(airspeed_m_s=15.0),
                             11.0)
    assert "turn_min_airspeed" not in level.clamped  # wings level: the envelope's minimum
    assert level.values["airspeed_cmd_m_s"] == params.envelope.airspeed_min_m_s


def test_thrust_feed_forward_follows_speed_climb_and_turn(params):
    def thrust(v_cmd, climb=0.0, w=0.0):
        port = RecordingPort()
        ad = Px4Adapter(port, params, ORIGIN)  # at the commanded speed: no loop error
        ad.command(GuidanceCommand(v_cmd, w, 0.0, climb), px4_state(airspeed_m_s=v_cmd), 10.0)
        return _att(port)[0][2]
    base = thrust(20.0)
    assert base == pytest.approx(0.56)
    assert thrust(25.0) == pytest.approx(base + 5 * 0.03)  # more drag to beat
    assert thrust(20.0, climb=2.0) == pytest.approx(base + 2 * 0.035)
    assert thrust(20.0, w=0.5) > base + 0.01  # the turn's induced drag


def test_speed_integral_does_not_wind_up_at_full_throttle(params):
    port = RecordingPort()
    ad = Px4Adapter(port, params, ORIGIN)
    t = 10.0
    for _ in range(40):  # 4 s far too slow: throttle pinned at 1
        ad.command(GuidanceCommand(30.0, 0.0, 0.0, 0.0), px4_state(airspeed_m_s=14.0), t)
        for k in range(1, 5):
            ad.stream(px4_state(airspeed_m_s=14.0), t + 0.1 * k)
        t += 0.5
    assert all(a[2] == 1.0 for a in _att(port))
    assert ad._speed_integ == 0.0
    port.calls.clear()
    ad.command(GuidanceCommand(20.0, 0.0, 0.0, 0.0), px4_state(airspeed_m_s=20.0), t)
    assert _att(port)[0][2] == pytest.approx(0.56)  # at speed again: no stored thrust


def test_pitch_trades_height_for_speed_and_integrates_height(params):
    def first_pitch(v, z=80.0):
        port = RecordingPort()
        ad = Px4Adapter(port, params, ORIGIN)
        ad.command(GuidanceCommand(20.0, 0.0, 0.0, 0.0), px4_state(airspeed_m_s=v, z_m=z), 10.0)
        return _att(port)[0][1], ad, port
    level, _, _ = first_pitch(20.0)
    trim24 = trim_pitch(-0.006, 0.078, 20.0, 24.0, 0.0)
    assert first_pitch(24.0)[0] == pytest.approx(trim24 + 0.08)  # too fast: nose up (capped)
    assert first_pitch(17.0)[0] < level  # too slow: nose down
    # sinking 0.5 m/s under a level command, tick after tick: each command restarts the
    # height reference at the plane, the integral of the climb-rate error stays
    sink = dict(ground_speed_m_s=20.0, gamma_rad=math.atan(-0.5 / 20.0))
    port = RecordingPort()
    ad = Px4Adapter(port, params, ORIGIN)
    t, first = 10.0, None
    for _ in range(8):
        ad.command(GuidanceCommand(20.0, 0.0, 0.0, 0.0),
                   px4_state(z_m=80.0 - 0.5 * (t - 10), **sink), t)
        first = _att(port)[0][1] if first is None else first
        for k in range(1, 5):
            ad.stream(px4_state(z_m=80.0 - 0.5 * (t + 0.1 * k - 10), **sink), t + 0.1 * k)
        t += 0.5
    ad.command(GuidanceCommand(20.0, 0.0, 0.0, 0.0), px4_state(z_m=80.0 - 0.5 * (t - 10), **sink), t)
    assert first == pytest.approx(level)
    assert _att(port)[-1][1] == pytest.approx(level + 0.02 * 0.5 * 4.0, abs=0.005)


def test_bad_trim_settings_are_refused(params):
    with pytest.raises(ValueError, match="trim airspeed"):
        Px4Adapter(RecordingPort(), params, ORIGIN, trim_airspeed_m_s=0.0)
    with pytest.raises(ValueError, match="alpha_lift"):
        Px4Adapter(RecordingPort(), params, ORIGIN, alpha_lift_rad=-0.1)


def test_a_non_finite_path_angle_never_poisons_the_height_integral(params):
    port = RecordingPort()
    ad = Px4Adapter(port, params, ORIGIN)
    ad.command(GuidanceCommand(20.0, 0.0, 0.0, 1.0), px4_state(), 10.0)
    for k, bad in enumerate((math.nan, math.inf, -math.inf), start=1):
        ad.stream(px4_state(gamma_rad=bad, ground_speed_m_s=20.0), 10.0 + 0.1 * k)
        ad.stream(px4_state(gamma_rad=0.1, ground_speed_m_s=bad), 10.05 + 0.1 * k)
    assert math.isfinite(ad._height_integ)
    assert all(math.isfinite(x) for a in _att(port) for x in a)


# --- against the real thing: the emulated PX4 (JSBSim relay_uav) over real UDP, lockstep ---
# --- the bank slew after (re-)engagement (as the ArduPlane adapter's) -------------------------
def _rate(params) -> float:
    return math.radians(params.companion.engage_bank_rate_deg_s)


def _fly(ad, times, cmd, st, cmd_every_s=0.5):
    """Commands at ``cmd_every_s`` (the first at times[0]), streams in between: the
    (time, Sent) of every setpoint sent, in order."""
    out, next_cmd = [], times[0]
    for t in times:
        if t >= next_cmd - 1e-9:
            sent = ad.command(cmd, st(t) if callable(st) else st, t)
            next_cmd = t + cmd_every_s
        else:
            sent = ad.stream(st(t) if callable(st) else st, t)
        out += [(t, s) for s in sent]
    return out


def _roll(sent) -> float:
    return float(sent.values["roll_rad"])


def test_px4_first_setpoint_slews_from_the_measured_bank_then_passes_unchanged(params):
    port = RecordingPort()
    ad = Px4Adapter(port, params, ORIGIN)
    step = _rate(params) * ad.stream_period_s  # 2 deg at 20 deg/s and 10 Hz
    measured = math.radians(-30.0)  # a restarted companion finds the plane banked left
    target = -math.radians(params.envelope.bank_max_deg)  # what LVFG asks at once
    cmd = GuidanceCommand(20.0, 5.0, 0.0, 0.0)
    (s,) = ad.command(cmd, px4_state(bank_rad=measured), 9.0)
    assert _roll(s) == pytest.approx(target) and "bank_slew" not in s.clamped  # not engaged
    ad.engage(px4_state(bank_rad=measured), 10.0)
    times = [10.0 + 0.1 * k for k in range(16)]
    # the aircraft follows; only the first setpoint is taken from the measured bank
    sent = _fly(ad, times, cmd, lambda t: px4_state(bank_rad=measured - 0.02 * (t - 10.0)))
    r = [_roll(s) for _, s in sent]
    assert r[0] == pytest.approx(measured - step)  # one step from where the aircraft is
    n = round((measured - target) / step)  # 10 steps to the target
    assert r[:n] == pytest.approx([measured - step * (k + 1) for k in range(n)])
    assert all("bank_slew" in s.clamped for _, s in sent[:n - 1])
    assert r[n - 1] == pytest.approx(target)  # reached (to rounding: the slew ends a step on)
    assert all("bank_slew" not in s.clamped for _, s in sent[n + 1:])
    assert r[n:] == pytest.approx([target] * (len(r) - n))
    # slewing is over: a command the other way is sent as it is (no lag in normal flight)
    (s,) = ad.command(GuidanceCommand(20.0, -5.0, 0.0, 0.0), px4_state(bank_rad=target), 11.7)
    assert _roll(s) == pytest.approx(-target) and "bank_slew" not in s.clamped


def test_px4_every_slewed_step_is_bounded_by_rate_times_dt(params):
    port = RecordingPort()
    ad = Px4Adapter(port, params, ORIGIN)
    rate, period = _rate(params), ad.stream_period_s
    # irregular: streams early (gated), late, a fresh command right after a stream
    times = [10.0, 10.03, 10.1, 10.3, 10.4, 10.5, 10.51, 10.62, 10.9, 11.0, 11.05, 11.2, 11.5]
    ad.engage(px4_state(), 10.0)
    sent = _fly(ad, times, GuidanceCommand(20.0, -5.0, 0.0, 0.0), px4_state(bank_rad=0.0))
    assert len(sent) >= 10 and all("bank_slew" in s.clamped for _, s in sent)
    prev_t, prev_r = None, 0.0  # measured: level
    for t, s in sent:
        dt = period if prev_t is None else min(max(t - prev_t, 0.0), period)
        assert abs(_roll(s) - prev_r) <= rate * dt + 1e-9, (t, _roll(s), prev_r)
        prev_t, prev_r = t, _roll(s)
    assert 0.0 < _roll(sent[0][1]) < _roll(sent[-1][1]) < math.radians(params.envelope.bank_max_deg)


def test_px4_every_engagement_restarts_the_slew(params):
    port = RecordingPort()
    ad = Px4Adapter(port, params, ORIGIN)
    step = _rate(params) * ad.stream_period_s
    cmd, lvl = GuidanceCommand(20.0, 5.0, 0.0, 0.0), px4_state(bank_rad=0.0)
    ad.engage(lvl, 10.0)
    sent = _fly(ad, [10.0 + 0.1 * k for k in range(30)], cmd, lvl)
    assert _roll(sent[-1][1]) == pytest.approx(-math.radians(params.envelope.bank_max_deg))
    banked = px4_state(bank_rad=math.radians(10.0))
    leaves = (ad.release, lambda: ad.hold(Orbit(0.0, 0.0, 90.0, 45.0), lvl, 13.0), lambda: None)
    for k, leave in enumerate(leaves):
        leave()
        t = 14.0 + k
        ad.engage(banked, t)
        (s,) = ad.command(cmd, banked, t)
        assert _roll(s) == pytest.approx(math.radians(10.0) - step) and "bank_slew" in s.clamped


def test_px4_measured_bank_beyond_the_envelope_or_not_finite(params):
    lim = math.radians(params.envelope.bank_max_deg)
    port = RecordingPort()
    ad = Px4Adapter(port, params, ORIGIN)
    step = _rate(params) * ad.stream_period_s
    cmd = GuidanceCommand(20.0, 5.0, 0.0, 0.0)  # target hard left
    ad.engage(px4_state(bank_rad=math.radians(70.0)), 10.0)  # measured 70 deg right
    (s,) = ad.command(cmd, px4_state(bank_rad=math.radians(70.0)), 10.0)
    assert _roll(s) == pytest.approx(lim)  # 70 - 2 = 68 deg: the envelope still wins
    assert {"bank", "bank_slew"} <= set(s.clamped)
    for k, bad in enumerate((math.nan, math.inf, -math.inf)):  # an unknown bank: taken as level
        ad.engage(px4_state(), 11.0 + k)
        (s,) = ad.command(cmd, px4_state(bank_rad=bad), 11.0 + k)
        assert _roll(s) == pytest.approx(-step) and math.isfinite(s.values["pitch_rad"])
        (s2,) = ad.stream(px4_state(bank_rad=bad), 11.1 + k)  # later steps: from the last sent
        assert _roll(s2) == pytest.approx(-2 * step)


def test_px4_no_course_rate_wind_up_while_slewing(params):
    port = RecordingPort()
    ad = Px4Adapter(port, params, ORIGIN)
    w = 0.3
    target = -math.atan(20.0 * w / 9.80665)  # 31.5 deg left: 16 steps of 2 deg from level
    ad.engage(px4_state(), 10.0)
    # the plane never turns at all while the bank is slewed (measured course rate 0)
    sent = _fly(ad, [10.0 + 0.1 * k for k in range(26)], GuidanceCommand(20.0, w, 0.0, 0.0),
                px4_state(turn_rate_rad_s=0.0))
    r = [_roll(s) for _, s in sent]
    k_end = next(k for k, (_, s) in enumerate(sent) if "bank_slew" not in s.clamped)
    assert r[k_end] == pytest.approx(target)  # reached with no integral behind it...
    assert r[-1] < target - 0.01  # ...which only then starts to bank harder for the missing rate


def test_px4_slew_rate_from_the_params_and_preflight_uses_the_stream_rate(params):
    import dataclasses

    from companion.adapters.px4 import DEFAULT_STREAM_HZ
    from companion.preflight import PX4_STREAM_HZ

    slow = dataclasses.replace(params, companion=dataclasses.replace(
        params.companion, engage_bank_rate_deg_s=4.0))
    port = RecordingPort()
    ad = Px4Adapter(port, slow, ORIGIN, stream_hz=20.0)
    ad.engage(px4_state(), 10.0)
    (s,) = ad.command(GuidanceCommand(20.0, 5.0, 0.0, 0.0), px4_state(), 10.0)
    assert _roll(s) == pytest.approx(-math.radians(4.0) / 20.0)
    assert PX4_STREAM_HZ == DEFAULT_STREAM_HZ  # COM_OF_LOSS_T is checked against it


class LinkPort:
    """The adapter's port onto a tests.emulator_link.Link (real MAVLink bytes over UDP)."""

    def __init__(self, link: Link) -> None:
        self.link, self.mav = link, link.mav

    def command_int(self, command, frame, p1=0.0, p2=0.0, p3=0.0, p4=0.0, x=0, y=0, z=0.0):
        self.mav.command_int_send(self.link.sysid, 1, frame, command, 0, 0, p1, p2, p3, p4,
                                  x, y, z)
        return True

    def command_long(self, command, *p):
        self.mav.command_long_send(self.link.sysid, 1, command, 0, *[*p, 0, 0, 0, 0, 0, 0, 0][:7])
        return True

    def set_attitude_target(self, type_mask, q, thrust=0.0):
        self.mav.set_attitude_target_send(0, self.link.sysid, 1, type_mask, list(q), 0, 0, 0,
                                          thrust)
        return True

    def set_position_target_global_int(self, type_mask, lat_e7, lon_e7, alt_m, vel_ned):
        self.mav.set_position_target_global_int_send(0, self.link.sysid, 1, 6, type_mask,
                                                     lat_e7, lon_e7, alt_m, *vel_ned,
                                                     0, 0, 0, 0, 0)
        return True


class Flight:
    """One emulated PX4 in OFFBOARD flown by a Px4Adapter; state from the world's truth."""

    def __init__(self, world: World, params) -> None:
        self.w, self.link = world, Link(world)
        self.origin = GeoOrigin(*world.vehicles[0].vehicle.cfg.home)
        self.ad = Px4Adapter(LinkPort(self.link), params, self.origin)
        self._prev: tuple[float, float] | None = None
        self.w_meas = 0.0

    def state(self) -> VehicleState:
        st = self.w.states()[0]
        x, y, z = (float(c) for c in self.origin.to_enu(st.lat_deg, st.lon_deg, st.alt_amsl_m))
        chi = math.atan2(st.v_north_m_s, st.v_east_m_s)
        gs = math.hypot(st.v_north_m_s, st.v_east_m_s)
        return VehicleState(self.w.t_s, x, y, z, chi, math.atan2(st.climb_m_s, gs),
                            st.airspeed_m_s, self.w_meas, 0.0, st.roll_rad, gs, "OFFBOARD", True)

    def fly(self, seconds: float, cmd: GuidanceCommand) -> list[VehicleState]:
        out, end, next_cmd = [], self.w.t_s + seconds - 1e-9, self.w.t_s
        while self.w.t_s < end:
            s = self.state()
            if self.w.t_s >= next_cmd - 1e-9:
                self.ad.command(cmd, s, self.w.t_s)
                next_cmd += 0.5
            else:
                self.ad.stream(s, self.w.t_s)
            self.link.pump(0.05)
            chi = self.state().chi_rad
            if self._prev is not None:
                d = math.remainder(chi - self._prev[1], 2 * math.pi) / (self.w.t_s - self._prev[0])
                self.w_meas += (d - self.w_meas) * 0.25
            self._prev = (self.w.t_s, chi)
            out.append(self.state())
        return out


@pytest.fixture
def flight(params):
    cfg = VehicleConfig(personality="px4", udp_port=0, tcp_port=-1, boot_delay_s=0.0,
                        start="air", start_alt_m=120.0)
    with World([cfg], speedup=None) as w:
        f = Flight(w, params)
        f.link.pump(0.5)
        f.ad.prime(f.state(), w.t_s)
        f.link.pump(0.1)
        assert f.link.long(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0) == mav.MAV_RESULT_ACCEPTED
        assert w.vehicles[0].vehicle.mode == (6 << 16)  # OFFBOARD
        yield f
        f.link.close()


def test_emulated_px4_flies_a_slow_banked_turn_level(flight):
    """14 m/s at 45 deg of bank: the trim pitch for n / v^2 keeps it level and turning (a
    fixed trim pitch sank it and the turn rate collapsed, measured in SITL)."""
    w = 9.80665 * math.tan(math.radians(45.0)) / 14.0
    flight.fly(8.0, GuidanceCommand(14.0, 0.0, 0.0, 0.0))
    z0 = flight.state().z_m
    track = flight.fly(12.0, GuidanceCommand(14.0, w, 0.0, 0.0))
    zs = [s.z_m for s in track]
    assert max(abs(z - z0) for z in zs) < 3.0, (min(zs) - z0, max(zs) - z0)
    tail = track[-40:]  # the last 2 s
    assert sum(s.turn_rate_rad_s for s in tail) / len(tail) > 0.85 * w
    assert min(s.airspeed_m_s for s in track) > 12.0


def test_emulated_px4_speed_step_keeps_its_height(flight):
    flight.fly(6.0, GuidanceCommand(20.0, 0.0, 0.0, 0.0))
    z0 = flight.state().z_m
    up = flight.fly(8.0, GuidanceCommand(24.0, 0.0, 0.0, 0.0))
    assert abs(up[-1].airspeed_m_s - 24.0) < 0.7
    down = flight.fly(8.0, GuidanceCommand(16.0, 0.0, 0.0, 0.0))
    assert abs(down[-1].airspeed_m_s - 16.0) < 0.7
    assert max(abs(s.z_m - z0) for s in up + down) < 4.0


def test_emulated_px4_restarted_companion_slews_from_the_planes_bank(flight, params):
    """A companion restarted in a 40 deg left turn, asked for a hard right turn at once: the
    first setpoint is one step from the plane's measured bank, and the plane rolls at the slew
    rate instead of snapping 90 deg across (real MAVLink to the emulated PX4 on JSBSim)."""
    w_left = 9.80665 * math.tan(math.radians(40.0)) / 20.0
    flight.fly(6.0, GuidanceCommand(20.0, w_left, 0.0, 0.0))
    measured = flight.state().bank_rad
    assert measured < math.radians(-30.0)  # banked left (right wing up)
    ad = Px4Adapter(LinkPort(flight.link), params, flight.origin)  # the new companion
    flight.ad = ad
    rate = _rate(params)
    s0 = flight.state()
    ad.engage(s0, flight.w.t_s)
    t0, sent, rolls = flight.w.t_s, [], []
    right = GuidanceCommand(20.0, -1.0, 0.0, 0.0)  # hard right: the envelope's +50 deg
    next_cmd = t0
    while flight.w.t_s < t0 + 1.5:
        s = flight.state()
        if flight.w.t_s >= next_cmd - 1e-9:
            sent += ad.command(right, s, flight.w.t_s)
            next_cmd += 0.5
        else:
            sent += ad.stream(s, flight.w.t_s)
        flight.link.pump(0.05)
        rolls.append((flight.w.t_s - t0, flight.state().bank_rad))
    assert abs(_roll(sent[0]) - s0.bank_rad) <= rate * ad.stream_period_s + 1e-9
    assert "bank_slew" in sent[0].clamped
    # what the plane did: no faster than the slew (+ a little lag/overshoot of its roll loop)
    for t, r in rolls:
        assert r - s0.bank_rad <= rate * (t + ad.stream_period_s) + math.radians(3.0), (t, rolls)
    assert rolls[-1][1] > s0.bank_rad + math.radians(15.0)  # and it does roll right


def test_emulated_px4_switch_to_offboard_keeps_the_hold_s_bank(params):
    """The operator's OFFBOARD switch while the companion primes: nothing changes until the
    first command. With a position setpoint latched at the start of the wait, PX4 turned
    for that point at the switch (SITL: 54 deg of bank the wrong way, 80 m off the orbit)."""
    cfg = VehicleConfig(personality="px4", udp_port=0, tcp_port=-1, boot_delay_s=0.0,
                        start="air", start_alt_m=120.0)
    with World([cfg], speedup=None) as w:
        f = Flight(w, params)
        v = w.vehicles[0].vehicle
        f.link.pump(0.5)
        lat, lon = v.latlon_of(150.0, 0.0)  # parked counter-clockwise, as the mission does
        assert f.link.int_(mav.MAV_CMD_DO_ORBIT, -45.0, math.nan, math.nan, math.nan,
                           int(lat * 1e7), int(lon * 1e7), 120.0) == mav.MAV_RESULT_ACCEPTED
        for _ in range(60):  # 30 s in Hold, primed at 2 Hz as the companion's loop does
            f.ad.prime(replace(f.state(), mode="AUTO.LOITER"), w.t_s)
            f.link.pump(0.5)
        f.ad.prime(replace(f.state(), mode="AUTO.LOITER"), w.t_s)
        bank0 = f.state().bank_rad
        assert bank0 < -0.3  # circling left
        assert f.link.long(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0) == mav.MAV_RESULT_ACCEPTED
        assert v.mode == (6 << 16)
        banks = []
        for _ in range(10):  # up to the companion's next tick (0.5 s): primed, no command
            f.link.pump(0.05)
            banks.append(f.state().bank_rad)
        assert max(abs(b - bank0) for b in banks) < math.radians(8.0), (bank0, banks)
        f.link.close()
