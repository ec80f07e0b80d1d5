"""The companion against the ArduPlane emulator over real UDP: engage in GUIDED with ACKed
commands, reach the orbit, release on the pilot's mode change, and each failure injected
with the state it enters and the command it sends asserted."""

from __future__ import annotations

import math

import pytest
from pymavlink import mavutil

from companion.adapters.ardupilot import loiter_radius_m
from companion.adapters.base import Envelope
from companion.supervisor import State
from tests._companion_peer import make_table
from tests._companion_sitl import sitl

mav = mavutil.mavlink
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def table(tmp_path_factory):
    # orbit centre 30 m north of the convoy at 80 m; no orbits east of x = 700 (masked)
    return make_table(tmp_path_factory.mktemp("sitl") / "o.table", x0=-1000, y0=-400,
                      size_m=3000, masked_x_above=700.0)


def convoy_near(s, dx=60.0, v=4.0):
    st = s.link.state()
    x0, y0, t0 = st.x_m + dx, st.y_m, s.t
    return lambda t: (x0 + v * (t - t0), y0)


def test_engages_acks_reaches_orbit_and_releases_on_mode_change(params, table):
    with sitl(params, table) as s:
        s.convoy = convoy_near(s)
        assert s.wait(lambda: s.comp.supervisor.state == State.ENGAGED, 10)
        assert s.wait(lambda: s.link.ack(mav.MAV_CMD_GUIDED_CHANGE_SPEED) is not None, 5)
        assert s.link.ack(mav.MAV_CMD_GUIDED_CHANGE_SPEED).result == mav.MAV_RESULT_ACCEPTED
        assert s.wait(lambda: s.link.ack(mav.MAV_CMD_GUIDED_CHANGE_ALTITUDE) is not None, 5)
        assert s.link.ack(mav.MAV_CMD_GUIDED_CHANGE_ALTITUDE).result == mav.MAV_RESULT_ACCEPTED
        # on the orbit within a minute of sim time (the NMPC may settle its turn direction
        # first), then staying there: mean |r - r_d| over 20 s
        s.wait(lambda: False, 60.0)
        assert abs(s.link.state().z_m - 80.0) < 3.0
        errs = []
        for _ in range(20):
            s.wait(lambda: False, 1.0)
            errs.append(s.orbit_error())
        assert sum(errs) / len(errs) < 10.0, errs
        assert s.vehicle.p.g.roll_cd_t > s.t - 1.0  # the emulator took our roll override
        # the pilot switches to FBWA (5) from the GCS: released at once, nothing more sent
        s.gcs_set_mode(5)
        assert s.wait(lambda: s.comp.supervisor.state == State.RELEASED, 5)
        n = s.comp.counters.commands
        s.wait(lambda: False, 3.0)
        assert s.comp.counters.commands == n
        assert any(L["state"] == "released" and "FBWA" in " ".join(L["reasons"])
                   for L in s.lines())
        # and back to GUIDED: engaged again
        s.gcs_set_mode(15)
        assert s.wait(lambda: s.comp.supervisor.state in (State.ENGAGED, State.DEGRADED), 5)


def test_stale_track_hold_then_hand_back_then_recover(params, table):
    c = params.companion
    with sitl(params, table) as s:
        s.convoy = convoy_near(s)
        assert s.wait(lambda: s.orbit_error() < 15.0, 60)
        s.feeding = False
        assert s.wait(lambda: s.comp.supervisor.state == State.HOLDING, c.track_predict_s + 3)
        held = s.comp.hold_orbit
        assert s.wait(lambda: s.comp.supervisor.state == State.HANDED_BACK, c.track_hold_s + 3)
        # the hand-back: DO_REPOSITION at the held orbit centre, accepted, loitering there
        assert s.wait(lambda: s.link.ack(mav.MAV_CMD_DO_REPOSITION) is not None, 3)
        assert s.link.ack(mav.MAV_CMD_DO_REPOSITION).result == mav.MAV_RESULT_ACCEPTED
        lt = s.vehicle.loiter
        n, e = s.vehicle.ne_of_latlon(*_latlon(held))
        assert math.hypot(lt.north_m - n, lt.east_m - e) < 2.0
        # the radius: r_d - 16 m, but a turn ArduPlane can fly at the speed it keeps (50 deg)
        v_kept = s.vehicle.p.g.airspeed_target
        assert v_kept is not None
        r_kept = loiter_radius_m(held.radius_m, Envelope(params.envelope).turn_radius_m(v_kept))
        assert lt.ccw and lt.radius_m == pytest.approx(r_kept, abs=0.01)
        assert lt.radius_m >= held.radius_m - 16.0
        assert s.vehicle.p.mode_name(s.vehicle.mode) == "GUIDED"
        n_cmd = s.comp.counters.commands
        s.wait(lambda: False, 3.0)
        assert s.comp.counters.commands == n_cmd  # handed back: silent
        s.feeding = True
        assert s.wait(lambda: s.comp.supervisor.state in (State.ENGAGED, State.DEGRADED), 5)
        assert s.wait(lambda: s.comp.counters.commands > n_cmd, 3)


def _latlon(orbit):
    from tests._companion_sitl import ORIGIN_SITL

    lat, lon, _ = ORIGIN_SITL.to_geodetic((orbit.centre_x_m, orbit.centre_y_m, 0.0))
    return float(lat), float(lon)


def test_outside_table_holds_last_valid_orbit_and_link_silence_stops(params, table):
    with sitl(params, table, guidance="lvfg") as s:
        st = s.link.state()
        x0, t0 = 690.0, s.t  # the convoy drives east into the masked cells (x > 700)
        s.convoy = lambda t: (x0 + 4.0 * (t - t0), st.y_m)
        assert s.wait(lambda: "outside_table" in s.comp.supervisor.reasons, 10)
        held = s.comp.last_orbit
        assert held.centre_x_m <= 700.0 + 20.0
        n = s.comp.counters.commands
        assert s.wait(lambda: s.comp.counters.commands > n + 3, 5)  # still commanding
        assert s.comp.last_orbit == held
        # MAVLink silence: the world stops; the companion stops commanding, never crashes
        s.world.stop()
        assert _wall_wait(lambda: s.comp.supervisor.state == State.LINK_LOST, 8.0)
        n = s.comp.counters.commands
        _wall_wait(lambda: False, 1.0)
        assert s.comp.counters.commands == n
        s.world.start()
        assert _wall_wait(lambda: s.comp.supervisor.state != State.LINK_LOST, 10.0)


def _wall_wait(pred, wall_s):
    import time

    end = time.monotonic() + wall_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.05)
    return bool(pred())


class _Exploding:
    """A guidance law whose solver always fails (raises)."""

    name, horizon, ts_s, counters = "exploding", 6, 0.5, None

    def step(self, inp):
        raise RuntimeError("solver exploded")

    def reset(self):
        pass

    def not_flown(self):
        pass


def test_solver_failure_and_missing_pair_fly_lvfg_alone(params, table):
    with sitl(params, table, expect_pair=True) as s:
        s.comp.guidance = _Exploding()
        s.convoy = convoy_near(s)
        assert s.wait(lambda: s.comp.supervisor.state == State.DEGRADED and {
            "pair_missing", "solver_fallback"} <= set(s.comp.supervisor.reasons), 10)
        n = s.comp.counters.commands
        assert s.wait(lambda: s.comp.counters.commands > n + 5, 5)  # still flying: LVFG
        assert s.comp.counters.guidance_errors > 5
        assert s.comp.counters.guidance_status.get("fallback_lvfg", 0) > 5
        acks = []  # (each new command clears its last ACK: collect a few)
        s.wait(lambda: bool(a := s.link.ack(mav.MAV_CMD_GUIDED_CHANGE_ALTITUDE))
               and acks.append(a.result) is None and len(acks) >= 3, 5)
        assert acks and set(acks) == {mav.MAV_RESULT_ACCEPTED}
        assert s.vehicle.p.g.roll_cd_t > s.t - 1.5  # the override is live in the autopilot


def test_link_over_the_emulators_tcp_server(params):
    """The same link over TCP (ArduPilot SITL's SERIAL0 convention), against the emulator."""
    import time

    from companion.clock import ExternalClock
    from companion.mavlink_link import MavlinkLink, parse_connection
    from tests import _companion_sitl as h

    if h.World is None:
        pytest.skip("the SITL emulator (sim.world) is not importable")
    World, ORIGIN_SITL = h.World, h.ORIGIN_SITL
    cfg = h.VehicleConfig(udp_port=-1, tcp_port=0, start="air", boot_delay_s=0.0)
    with World([cfg], speedup=5.0) as w:
        clock = ExternalClock(wall_timeout_s=1.0)
        w.start()
        with MavlinkLink(parse_connection(f"tcp:127.0.0.1:{w.vehicles[0].tcp_port}"),
                         clock=clock, origin=ORIGIN_SITL, on_time=clock.set,
                         use_telemetry_time=True) as link:
            link.start()
            end = time.monotonic() + 10
            while link.state() is None and time.monotonic() < end:
                time.sleep(0.05)
            s = link.state()
            assert s is not None and link.autopilot == "ardupilot" and s.mode == "GUIDED"
            assert abs(s.z_m - 100.0) < 5.0 and 12.0 < s.airspeed_m_s < 30.0
            link.command_int(mav.MAV_CMD_GUIDED_CHANGE_SPEED, mav.MAV_FRAME_GLOBAL,
                             float(mav.SPEED_TYPE_AIRSPEED), 22.0)
            end = time.monotonic() + 5
            while link.ack(mav.MAV_CMD_GUIDED_CHANGE_SPEED) is None and time.monotonic() < end:
                time.sleep(0.05)
            assert link.ack(mav.MAV_CMD_GUIDED_CHANGE_SPEED).result == mav.MAV_RESULT_ACCEPTED
        w.stop()
