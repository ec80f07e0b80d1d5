"""The monitor's state model (validation, staleness, relay-chain graph) and its HTTP edge."""

from __future__ import annotations

import json
import re
import urllib.error
import urllib.request

import numpy as np
import pytest
from shapely.geometry import Polygon

from companion import messages as m
from companion.clock import ManualClock
from gcs_bridge.monitor.server import STATIC, MonitorServer, map_json
from gcs_bridge.monitor.state import MonitorState, exact_link
from gcs_bridge.relay_point import RelayPoint, encode_relay_point
from gcs_bridge.urban import Building, UrbanMap


def wall_map() -> UrbanMap:
    """One 40 m tall wall at x = 100..110 between a GCS at x = 0 and a convoy at x = 200."""
    wall = Polygon([(100, -100), (110, -100), (110, 100), (100, 100)])
    low = Polygon([(300, 0), (320, 0), (320, 20), (300, 20)])
    return UrbanMap((Building("wall", 40.0, wall), Building("low", 5.0, low)), None, (-50, -150, 350, 150))


def status(uid: str, seq: int, **kw) -> bytes:
    base = dict(uav_id=uid, seq=seq, stamp_s=float(seq), state="engaged")
    base.update(kw)
    return m.encode_status(m.StatusMsg(**base))


def track(seq: int, x: float, y: float, fix_ok: bool = True) -> bytes:
    return m.encode_track(m.ConvoyTrackMsg(seq, float(seq), (m.TrackPoint(float(seq), x, y),),
                                           (m.TrackPoint(seq + 1.0, x + 5, y),), fix_ok, "test"))


KEY = "convoy-relay/t/uav/{}/status"


def test_bad_payloads_are_counted_and_dropped():
    st = MonitorState(ManualClock())
    st.on_status(KEY.format("u1"), b"{nope")
    st.on_status(KEY.format("u1"), status("u1", 1, state="flying"))
    st.on_status(KEY.format("u2"), status("u1", 1))  # id does not match the key
    st.on_track(b'{"schema":"convoy-relay/convoy-track","version":9}')
    st.on_plan("convoy-relay/t/uav/u1/plan", b"[]")
    st.on_relay_point(b'{"schema":"x"}')
    snap = st.snapshot()
    assert snap["uavs"] == [] and snap["track"] is None
    assert snap["bad"] == {"status/json": 1, "status/field": 2, "track/version": 1, "plan/json": 1,
                           "relay/field": 1}


def test_status_trail_plan_staleness_and_failures():
    clock = ManualClock(100.0)
    st = MonitorState(clock, stale_s=3.0)
    for i in range(5):
        st.on_status(KEY.format("u1"), status("u1", i + 1, position_m=(i * 10.0, 0.0, 60.0),
                                              solve_ms=40.0 + i, in_area=True,
                                              counters={"solver_fail": 2, "ticks": 9, "overruns": 0,
                                                        "no_fly_inside": 3, "loiter_zone_held": 4}))
        clock.advance(0.5)
    plan = m.PlanMsg("u1", 1, 1.0, tuple(m.PlanPoint(1.0 + k, k, 0.0, 60.0) for k in range(6)))
    st.on_plan("convoy-relay/t/uav/u1/plan", m.encode_plan(plan))
    st.on_liveliness("convoy-relay/t/alive/uav/u1", True)
    st.on_liveliness("convoy-relay/t/alive/gcs", True)
    s = st.snapshot()
    (u,) = s["uavs"]
    assert u["state"] == "engaged" and u["solve_ms"] == 44.0 and u["alive"] is True
    assert len(u["trail"]) == 5 and u["trail"][-1] == [40.0, 0.0, 60.0]
    assert len(u["plan"]) == 6 and not u["stale"] and not u["plan_stale"]
    # failure-like counters only, non-zero only (ticks inside a no-fly zone among them)
    assert u["failures"] == {"solver_fail": 2, "no_fly_inside": 3}
    # not a failure, but the autopilot's own loiter is held back from a zone: a notice
    assert u["notices"] == {"loiter_zone_held": 4}
    assert u["status_age_s"] == pytest.approx(0.5) and s["gcs"]["alive"] is True
    clock.advance(5.0)
    st.on_liveliness("convoy-relay/t/alive/uav/u1", False)
    u = st.snapshot()["uavs"][0]
    assert u["stale"] and u["plan_stale"] and u["alive"] is False
    json.loads(st.snapshot_json())  # strict JSON (no NaN)


def test_track_flags_and_staleness():
    clock = ManualClock()
    st = MonitorState(clock, stale_s=2.0)
    st.on_track(track(1, 10.0, 20.0, fix_ok=False))
    t = st.snapshot()["track"]
    assert t["fix_ok"] is False and t["recent"] == [[10.0, 20.0]] and t["planned"] == [[15.0, 20.0]]
    assert not t["stale"]
    clock.advance(2.5)
    assert st.snapshot()["track"]["stale"]


def _range_only(a, b):
    return float(np.linalg.norm(np.subtract(a, b))) <= 300.0


def test_chain_graph_finds_a_path_through_uavs():
    clock = ManualClock()
    st = MonitorState(clock, gcs_xyz=(0.0, 0.0, 10.0), link=_range_only)
    assert st.snapshot()["chain"]["state"] == "unknown"  # no track yet
    st.on_track(track(1, 600.0, 0.0))
    ch = st.snapshot()["chain"]
    assert ch["state"] == "broken" and "no LOS/range path" in ch["why"]
    st.on_status(KEY.format("u2"), status("u2", 1, position_m=(550.0, 0.0, 60.0)))
    assert st.snapshot()["chain"]["state"] == "broken"  # u2 reaches the convoy, not the GCS
    st.on_status(KEY.format("relay"), status("relay", 1, position_m=(280.0, 0.0, 60.0)))
    ch = st.snapshot()["chain"]
    assert ch["state"] == "connected" and ch["path"] == ["GCS", "relay", "u2", "convoy"]
    clock.advance(10.0)
    st.on_track(track(2, 600.0, 0.0))  # UAV positions now stale: they do not count
    ch = st.snapshot()["chain"]
    assert ch["state"] == "broken" and "stale or unplaced: relay, u2" in ch["why"]
    assert MonitorState(clock, link=_range_only).snapshot()["chain"]["why"].startswith("GCS position")
    assert MonitorState(clock).snapshot()["chain"]["why"] == "no LOS model loaded"


def test_chain_uses_the_real_los_model():
    umap = wall_map()
    st = MonitorState(ManualClock(), gcs_xyz=(0.0, 0.0, 10.0), link=exact_link(umap, 300.0))
    st.on_track(track(1, 200.0, 0.0))
    assert st.snapshot()["chain"]["state"] == "broken"  # the wall blocks GCS - convoy
    st.on_status(KEY.format("u1"), status("u1", 1, position_m=(105.0, 0.0, 30.0)))  # inside the wall
    assert st.snapshot()["chain"]["state"] == "broken"
    st.on_status(KEY.format("u1"), status("u1", 2, position_m=(105.0, 0.0, 80.0)))  # above it
    assert st.snapshot()["chain"]["path"] == ["GCS", "u1", "convoy"]


def test_no_fly_zones_are_listed_and_a_uav_inside_one_is_flagged():
    from companion.guidance import NoFlyZone
    from companion.no_fly import NoFlyZones

    clock = ManualClock(100.0)
    zones = NoFlyZones("z.toml", ("depot", "school"),
                       (NoFlyZone(0.0, 0.0, 20.0), NoFlyZone(100.0, 0.0, 5.0)))
    st = MonitorState(clock, no_fly=zones)
    st.on_status(KEY.format("u1"), status("u1", 1, position_m=(10.0, 5.0, 60.0)))
    st.on_status(KEY.format("u2"), status("u2", 1, position_m=(50.0, 0.0, 60.0)))
    st.on_status(KEY.format("u3"), status("u3", 1))  # no position: no verdict
    s = st.snapshot()
    assert s["no_fly"] == [{"name": "depot", "x_m": 0.0, "y_m": 0.0, "radius_m": 20.0},
                           {"name": "school", "x_m": 100.0, "y_m": 0.0, "radius_m": 5.0}]
    assert [u["in_no_fly"] for u in s["uavs"]] == ["depot", None, None]
    assert MonitorState(clock).snapshot()["no_fly"] == []


def test_relay_point_is_shown():
    st = MonitorState(ManualClock())
    rp = RelayPoint(100.0, 50.0, 60.0, 45.0, 0.8, (0.0, 0.0, 10.0), "case1")
    st.on_relay_point(encode_relay_point(rp))
    got = st.snapshot()["relay_point"]
    assert got["x_m"] == 100.0 and got["coverage"] == 0.8 and not got["stale"]


def _get(url: str) -> tuple[int, bytes, str]:
    try:
        with urllib.request.urlopen(url, timeout=5) as r:
            return r.status, r.read(), r.headers["Content-Type"]
    except urllib.error.HTTPError as e:
        return e.code, b"", ""


def test_http_server_serves_page_map_and_state():
    umap = wall_map()
    st = MonitorState(ManualClock())
    st.on_status(KEY.format("u1"), status("u1", 1))
    with MonitorServer(st, map_json(umap), port=0, title="t<est>") as srv:
        assert srv.url.startswith("http://127.0.0.1:")
        code, body, ctype = _get(srv.url)
        assert code == 200 and ctype.startswith("text/html") and b"/static/monitor.js" in body
        code, body, _ = _get(srv.url + "api/map")
        mp = json.loads(body)
        assert len(mp["buildings"]) == 2 and mp["buildings"][0]["h"] == 40.0
        assert mp["bounds"] == [-50, -150, 350, 150]
        code, body, _ = _get(srv.url + "api/state")
        assert json.loads(body)["uavs"][0]["id"] == "u1"
        assert _get(srv.url + "static/monitor.js")[0] == 200
        assert _get(srv.url + "static/monitor.css")[2].startswith("text/css")
        for bad in ("static/../state.py", "static/nope.js", "static/index.py", "etc/passwd"):
            assert _get(srv.url + bad)[0] == 404


def test_page_is_self_contained():
    for f in STATIC.iterdir():
        text = f.read_text()
        assert not re.search(r"(https?:)?//[a-z0-9.-]+\.[a-z]{2,}/", text, re.I), f"{f.name} loads from the network"
        assert "<script src=\"http" not in text and "@import" not in text


def test_monitor_checks_in_area_and_leaving_with_its_own_los():
    umap = wall_map()
    clock = ManualClock(10.0)
    st = MonitorState(clock, link=exact_link(umap, 300.0))
    # convoy at x = 150 (east of the wall), driving west towards it per its planned path
    tr = m.ConvoyTrackMsg(1, 10.0, (m.TrackPoint(10.0, 150.0, 0.0),),
                          (m.TrackPoint(12.0, 130.0, 0.0), m.TrackPoint(14.0, 112.0, 0.0)), True, "t")
    st.on_track(m.encode_track(tr))
    # the UAV says it is in the area and will stay; it is east of the convoy: true now
    st.on_status(KEY.format("u1"), status("u1", 1, position_m=(200.0, 0.0, 60.0), in_area=True,
                                          leaves_area_in_horizon=False))
    u = st.snapshot()["uavs"][0]
    assert u["in_area_los"] is True and u["leaves_los"] is None  # no plan yet
    # its plan crosses to the west of the wall at low height: the monitor sees it leaving
    plan = m.PlanMsg("u1", 1, 10.0, (m.PlanPoint(11.0, 180.0, 0.0, 60.0), m.PlanPoint(14.0, 60.0, 0.0, 30.0)))
    st.on_plan("convoy-relay/t/uav/u1/plan", m.encode_plan(plan))
    assert st.snapshot()["uavs"][0]["leaves_los"] is True
    # a UAV behind the wall, low: the monitor says not in area whatever the companion says
    st.on_status(KEY.format("u2"), status("u2", 1, position_m=(50.0, 0.0, 20.0), in_area=True))
    assert st.snapshot()["uavs"][1]["in_area_los"] is False
    clock.advance(10.0)
    assert st.snapshot()["uavs"][0]["in_area_los"] is None  # stale: no verdict


def test_chain_what_if_with_the_published_relay_point():
    clock = ManualClock()
    st = MonitorState(clock, gcs_xyz=(0.0, 0.0, 10.0), link=_range_only)
    st.on_track(track(1, 500.0, 0.0))
    st.on_status(KEY.format("u1"), status("u1", 1, position_m=(480.0, 0.0, 60.0)))
    assert "with_relay_point" not in st.snapshot()["chain"]
    st.on_relay_point(encode_relay_point(RelayPoint(250.0, 0.0, 60.0, 45.0, 0.9, (0.0, 0.0, 10.0))))
    ch = st.snapshot()["chain"]
    assert ch["state"] == "broken" and ch["with_relay_point"] == "connected"
    st.on_relay_point(encode_relay_point(RelayPoint(-250.0, 0.0, 60.0, 45.0, 0.9, (0.0, 0.0, 10.0))))
    assert st.snapshot()["chain"]["with_relay_point"] == "broken"
    # once a relay UAV reports from there, the real chain is connected and no what-if is shown
    st.on_status(KEY.format("relay"), status("relay", 1, position_m=(250.0, 0.0, 60.0)))
    ch = st.snapshot()["chain"]
    assert ch["state"] == "connected" and "with_relay_point" not in ch


def test_a_failing_snapshot_is_a_500_not_a_dead_server():
    def broken_link(a, b):
        raise RuntimeError("LOS model exploded")

    st = MonitorState(ManualClock(), gcs_xyz=(0.0, 0.0, 10.0), link=broken_link)
    st.on_track(track(1, 10.0, 0.0))
    with MonitorServer(st, map_json(wall_map()), port=0) as srv:
        code, _, _ = _get(srv.url + "api/state")
        assert code == 500 and st.bad["snapshot/error"] == 1
        assert _get(srv.url)[0] == 200  # the server still serves


def test_gcs_zone_sets_are_drawn_and_a_uav_not_on_the_newest_is_flagged():
    from companion.guidance import NoFlyZone
    from companion.no_fly import NoFlyZones

    clock = ManualClock(100.0)
    board = NoFlyZones("z.toml", ("depot",), (NoFlyZone(0.0, 0.0, 10.0),))
    st = MonitorState(clock, no_fly=board)
    st.on_status(KEY.format("u1"), status("u1", 1, position_m=(200.0, 0.0, 60.0),
                                          counters={"zones_flown": 1, "zones_gcs_seq": 0}))
    st.on_status(KEY.format("u2"), status("u2", 1, position_m=(0.0, 0.0, 60.0)))
    s = st.snapshot()
    assert [z["name"] for z in s["no_fly"]] == ["depot"] and s["no_fly_gcs_seq"] is None
    assert s["uavs"][0]["zones"] == {"flown": 1, "gcs_seq": 0, "behind": False}
    assert s["uavs"][1]["zones"] is None  # an older companion: nothing said
    two = m.NoFlyMsg(2, 50.0, NoFlyZones("g", ("school",), (NoFlyZone(200.0, 0.0, 20.0),)))
    st.on_no_fly(m.encode_no_fly(two))
    st.on_no_fly(m.encode_no_fly(m.NoFlyMsg(1, 40.0, NoFlyZones("g", (), ()))))  # older: ignored
    st.on_no_fly(b'{"schema": "convoy-relay/no-fly", "version": 1, "seq": 3, "stamp_s": 60,'
                 b' "zones": [{"x_m": 0, "y_m": 0, "radius_m": 0}]}')
    s = st.snapshot()
    assert [z["name"] for z in s["no_fly"]] == ["depot", "gcs:school"] and s["no_fly_gcs_seq"] == 2
    assert s["bad"] == {"no_fly/zone": 1}
    u1 = s["uavs"][0]
    assert u1["in_no_fly"] == "gcs:school" and u1["zones"]["behind"] is True
    st.on_status(KEY.format("u1"), status("u1", 2, position_m=(200.0, 0.0, 60.0),
                                          counters={"zones_flown": 2, "zones_gcs_seq": 2}))
    assert st.snapshot()["uavs"][0]["zones"] == {"flown": 2, "gcs_seq": 2, "behind": False}

