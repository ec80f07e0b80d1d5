"""Every convoy source: route player, scenario player, NMEA (UDP and a real pty serial
port), MAVLink GLOBAL_POSITION_INT over real UDP; with the bad-source cases."""

from __future__ import annotations

import os
import socket
import time

import numpy as np
import pytest
from pymavlink import mavutil

from companion.frames import GeoOrigin
from gcs_bridge import routes
from gcs_bridge.routes import Route, RouteError
from gcs_bridge.sources.base import Fix, JumpGuard
from gcs_bridge.sources.mavlink import MavlinkSource
from gcs_bridge.sources.nmea import NmeaError, NmeaSource, make_sentence, parse_sentence
from gcs_bridge.sources.route_player import RoutePlayer, scenario_player

ORIGIN = GeoOrigin(51.9037117, 4.4484964, 0.0)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _route() -> Route:
    return Route(np.array([0.0, 10.0, 20.0]), np.array([0.0, 50.0, 50.0]), np.array([0.0, 0.0, 50.0]), "t")


# --- route / scenario player ---------------------------------------------------------------
def test_route_player_follows_mission_time_and_plans_ahead():
    p = RoutePlayer(_route(), start_s=100.0)
    (f,) = p.poll(105.0)
    assert (f.t_s, f.x_m, f.y_m, f.fix_ok) == (105.0, 25.0, 0.0, True)
    plan = p.planned(105.0, horizon_s=6.0, step_s=2.0)
    assert [q.t_s for q in plan] == [107.0, 109.0, 111.0]
    assert plan[-1].x_m == pytest.approx(50.0) and plan[-1].y_m == pytest.approx(5.0)
    # the plan stops at the route's end; after it nothing is planned and the convoy stands
    assert p.planned(118.0, 10.0, 1.0)[-1].t_s == pytest.approx(120.0)
    assert p.planned(125.0, 10.0, 1.0) == []
    assert p.finished(120.5) and not p.finished(119.0)
    assert p.poll(500.0)[0].y_m == 50.0


def test_scenario_player_uses_the_builtin_route_on_sim_time(monkeypatch, tmp_path):
    monkeypatch.setattr(routes, "ROUTES_DIR", tmp_path)
    (tmp_path / "case7.csv").write_text("t_s,x_m,y_m\n0,10,10\n10,20,10\n")
    p = scenario_player("case7")
    assert p.name == "scenario:case7"
    assert p.poll(5.0)[0].x_m == pytest.approx(15.0)
    with pytest.raises(RouteError, match="no built-in route"):
        scenario_player("case8")


# --- jump guard ----------------------------------------------------------------------------
def test_jump_guard_flags_impossible_jumps_and_reanchors():
    g = JumpGuard(max_speed_m_s=30.0, reanchor_n=3)
    assert g.check(Fix(0.0, 0.0, 0.0)).fix_ok
    assert g.check(Fix(1.0, 20.0, 0.0)).fix_ok
    bad = g.check(Fix(2.0, 500.0, 0.0))
    assert not bad.fix_ok and "jump of 480 m" in bad.reason
    assert g.check(Fix(3.0, 40.0, 0.0)).fix_ok  # back near the reference
    # three mutually consistent fixes far away: the reference was wrong, re-anchor
    flags = [g.check(Fix(4.0 + i, 1000.0 + i, 0.0)).fix_ok for i in range(3)]
    assert flags == [False, False, True]
    assert g.check(Fix(8.0, 1010.0, 0.0)).fix_ok


# --- NMEA parser ---------------------------------------------------------------------------
def _lat_nmea(v: float) -> tuple[str, str]:
    a = abs(v)
    return f"{int(a):02d}{(a - int(a)) * 60:07.4f}", "N" if v >= 0 else "S"


def _lon_nmea(v: float) -> tuple[str, str]:
    a = abs(v)
    return f"{int(a):03d}{(a - int(a)) * 60:07.4f}", "E" if v >= 0 else "W"


def gga(lat: float, lon: float, quality: int = 1, talker: str = "GP") -> str:
    la, ns = _lat_nmea(lat)
    lo, ew = _lon_nmea(lon)
    return make_sentence(f"{talker}GGA,123519.00,{la},{ns},{lo},{ew},{quality},08,0.9,5.1,M,47.0,M,,")


def rmc(lat: float, lon: float, status: str = "A") -> str:
    la, ns = _lat_nmea(lat)
    lo, ew = _lon_nmea(lon)
    return make_sentence(f"GNRMC,123519.00,{status},{la},{ns},{lo},{ew},0.5,84.4,230394,,,A")


def test_parse_gga_and_rmc():
    f = parse_sentence(gga(51.9045, 4.4501))
    assert f is not None and f.kind == "GGA" and f.fix_ok and f.alt_m == 5.1
    assert f.lat_deg == pytest.approx(51.9045, abs=1e-6) and f.lon_deg == pytest.approx(4.4501, abs=1e-6)
    g = parse_sentence(rmc(-33.5, -70.25))
    assert g is not None and g.kind == "RMC" and g.lat_deg == pytest.approx(-33.5) and g.lon_deg == pytest.approx(-70.25)
    # the classic textbook sentence, checksum included
    h = parse_sentence("$GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,*47")
    assert h is not None and h.lat_deg == pytest.approx(48 + 7.038 / 60)
    assert parse_sentence(make_sentence("GPGSV,3,1,11,03,03,111,00")) is None


@pytest.mark.parametrize(
    ("line", "kind"),
    [
        ("$GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,*48", "checksum"),
        ("$GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,", "checksum"),
        ("$GPGGA,123519,4807.038,N*ZZ", "checksum"),
        ("GPGGA,123519*47", "malformed"),
        (make_sentence("GPGGA,1,2"), "malformed"),
        (make_sentence("GPGGA,123519,48x7.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,"), "field"),
        (make_sentence("GPGGA,123519,4807.038,Q,01131.000,E,1,08,0.9,545.4,M,46.9,M,,"), "field"),
        (make_sentence("GPGGA,123519,4867.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,"), "field"),
        (make_sentence("GPRMC,123519,A,,N,01131.000,E"), "field"),
        ("$" + "A" * 200 + "*00", "malformed"),
    ],
)
def test_bad_nmea_is_rejected_with_its_kind(line, kind):
    with pytest.raises(NmeaError) as ei:
        parse_sentence(line)
    assert ei.value.kind == kind


def test_lost_fix_sentences_are_flagged():
    for line in (gga(51.9, 4.45, quality=0), rmc(51.9, 4.45, status="V"),
                 make_sentence("GPGGA,123519,,,,,0,00,,,M,,M,,"), gga(51.9, 4.45, quality=6)):
        f = parse_sentence(line)
        assert f is not None and not f.fix_ok and f.lat_deg is None and "GPS" in f.reason


# --- NMEA source over real transports ------------------------------------------------------
def _collect(src, want: int, now: float = 1.0, tries: int = 200) -> list[Fix]:
    got: list[Fix] = []
    for _ in range(tries):
        got += src.poll(now)
        if len(got) >= want:
            break
        time.sleep(0.01)
    return got


def test_nmea_over_udp_with_bad_sentences_and_lost_fix():
    port = free_udp_port()
    lat, lon, _ = ORIGIN.to_geodetic([120.0, 80.0, 0.0])
    with NmeaSource(f"udp:127.0.0.1:{port}", ORIGIN) as src, socket.socket(
        socket.AF_INET, socket.SOCK_DGRAM
    ) as tx:
        # one datagram may carry several sentences; a bad checksum in the middle is dropped
        bad = gga(float(lat), float(lon)).replace("*", "*0")[:-3] + "\r\n"
        tx.sendto((gga(float(lat), float(lon)) + bad + make_sentence("GPGSV,1,1,00")).encode(),
                  ("127.0.0.1", port))
        tx.sendto(gga(float(lat), float(lon), quality=0).encode(), ("127.0.0.1", port))
        tx.sendto(b"\xff\xfe garbage\r\n", ("127.0.0.1", port))
        fixes = _collect(src, 2)
        time.sleep(0.05)
        fixes += src.poll(1.0)
    assert len(fixes) == 2
    assert fixes[0].fix_ok and fixes[0].x_m == pytest.approx(120.0, abs=0.2) and fixes[0].y_m == pytest.approx(80.0, abs=0.2)
    assert not fixes[1].fix_ok and "quality 0" in fixes[1].reason
    assert src.counters["checksum"] == 1 and src.counters["ignored"] == 1
    assert src.counters["malformed"] == 1 and src.counters["no_fix"] == 1


def test_nmea_over_a_real_pty_serial_port_flags_jumps():
    master, slave = os.openpty()
    try:
        dev = os.ttyname(slave)
        with NmeaSource(f"serial:{dev}:9600", ORIGIN, max_speed_m_s=30.0) as src:
            a = ORIGIN.to_geodetic([0.0, 0.0, 0.0])
            b = ORIGIN.to_geodetic([5000.0, 0.0, 0.0])  # 5 km in a second
            os.write(master, gga(float(a[0]), float(a[1])).encode())
            f1 = _collect(src, 1, now=10.0)
            # split across reads: a sentence arriving in two pieces is reassembled
            s = rmc(float(b[0]), float(b[1])).encode()
            os.write(master, s[:20])
            assert src.poll(11.0) == []
            os.write(master, s[20:])
            f2 = _collect(src, 1, now=11.0)
    finally:
        os.close(master)
        os.close(slave)
    assert f1[0].fix_ok and f1[0].x_m == pytest.approx(0.0, abs=0.2)
    assert not f2[0].fix_ok and "jump" in f2[0].reason
    assert src.counters["jump"] == 1


def test_bad_nmea_source_specs():
    with pytest.raises(ValueError, match="must be udp:HOST:PORT or serial"):
        NmeaSource("tcp:1.2.3.4:5", ORIGIN)
    with pytest.raises(ValueError, match="is not a number"):
        NmeaSource("udp:127.0.0.1:xx", ORIGIN)
    with pytest.raises(FileNotFoundError):
        NmeaSource("serial:/dev/does-not-exist", ORIGIN)
    with pytest.raises(ValueError, match="baud"):
        NmeaSource("serial:/dev/null:1234", ORIGIN)


# --- MAVLink source over real UDP ----------------------------------------------------------
def test_mavlink_global_position_int_with_lost_fix_and_jump():
    port = free_udp_port()
    with MavlinkSource(f"udpin:127.0.0.1:{port}", ORIGIN, sysid=3, max_speed_m_s=30.0) as src:
        tx = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=3, source_component=1)
        other = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=9, source_component=1)
        try:
            def pos(e: float, n: float, boot_ms: int, conn=tx) -> None:
                lat, lon, alt = ORIGIN.enu_to_mavlink([e, n, 0.0])
                conn.mav.global_position_int_send(boot_ms, lat, lon, alt, 0, 100, 0, 0, 9000)

            tx.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GROUND_ROVER, mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 0)
            pos(200.0, 100.0, 1000)
            pos(999.0, 999.0, 1000, conn=other)  # another system: ignored
            got = _collect(src, 1, now=1.0)
            assert len(got) == 1 and got[0].fix_ok
            assert got[0].x_m == pytest.approx(200.0, abs=0.05) and got[0].y_m == pytest.approx(100.0, abs=0.05)
            # the source answered the heartbeat by asking for the position rate
            ask = tx.recv_match(type="COMMAND_LONG", blocking=True, timeout=2.0)
            assert ask is not None and ask.command == mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
            assert ask.param1 == mavutil.mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
            # a 4 km jump in one second
            pos(4200.0, 100.0, 2000)
            jump = _collect(src, 1, now=2.0)
            assert not jump[0].fix_ok and "jump" in jump[0].reason
            # GPS lost: GPS_RAW_INT fix_type 0 flags the next positions, until it is back
            tx.mav.gps_raw_int_send(3_000_000, 0, 0, 0, 0, 65535, 65535, 0, 65535, 0)
            pos(205.0, 100.0, 3000)
            lost = _collect(src, 1, now=3.0)
            assert not lost[0].fix_ok and "fix_type 0" in lost[0].reason
            tx.mav.gps_raw_int_send(4_000_000, 3, 0, 0, 0, 100, 100, 0, 9000, 10)
            pos(0.0, 0.0, 4000)
            tx.mav.global_position_int_send(4100, 0, 0, 0, 0, 0, 0, 0, 0)  # "no position yet"
            pos(210.0, 100.0, 5000)
            rest = _collect(src, 3, now=5.0)
        finally:
            tx.close()
            other.close()
    assert [f.fix_ok for f in rest] == [False, False, True]
    assert "jump" in rest[0].reason  # (0, 0) is 200 m from the last good fix in 3 s
    assert "lat = lon = 0" in rest[1].reason
    assert src.counters["no_fix"] == 2 and src.counters["jump"] == 2


# --- a planned route for a live source -----------------------------------------------------
class _Scripted:
    """A boundary stand-in for a live source: yields the given fixes (unit test of the wrapper)."""

    def __init__(self, fixes):
        self.name, self.counters, self._fixes = "live", __import__("collections").Counter(), list(fixes)

    def poll(self, now_s):
        return [self._fixes.pop(0)] if self._fixes else []

    def planned(self, now_s, horizon_s, step_s):
        return []

    def close(self):
        self.closed = True


def test_planned_route_ahead_of_the_live_position():
    from gcs_bridge.sources.plan import PlannedSource, project

    route = _route()  # (0,0) -> (50,0) in 10 s -> (50,50) in 10 s
    assert project(route, 25.0, 3.0) == (pytest.approx(5.0), pytest.approx(3.0))
    src = PlannedSource(_Scripted([Fix(100.0, 40.0, 2.0), Fix(101.0, 0.0, 0.0, False, "lost"),
                                   Fix(102.0, 200.0, 200.0)]), route, max_off_m=30.0)
    src.poll(100.0)
    plan = src.planned(100.0, horizon_s=4.0, step_s=1.0)
    assert [p.t_s for p in plan] == [101.0, 102.0, 103.0, 104.0]
    assert (plan[0].x_m, plan[0].y_m) == (pytest.approx(45.0), pytest.approx(0.0))
    assert (plan[-1].x_m, plan[-1].y_m) == (pytest.approx(50.0), pytest.approx(10.0))
    src.poll(101.0)  # a flagged fix does not move the projection
    assert src.planned(101.0, 1.0, 1.0)[0].x_m == pytest.approx(45.0)
    src.poll(102.0)  # off the planned road: no plan, counted
    assert src.planned(102.0, 4.0, 1.0) == [] and src.counters["off_plan"] == 1
    assert src.name == "live+plan:t"
    src.close()
    assert src.source.closed


def test_cli_plan_is_only_for_live_sources(tmp_path, capsys):
    from gcs_bridge.cli import main

    r = tmp_path / "r.csv"
    r.write_text("t_s,x_m,y_m\n0,0,0\n1,1,0\n")
    assert main(["convoy", "--route", str(r), "--plan", str(r)]) == 2
    assert "--plan is for live sources" in capsys.readouterr().err
