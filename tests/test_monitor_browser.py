"""The operator page in a real headless browser (Debian's chromium, driven by Playwright):
it loads, draws the map's buildings, and updates when messages arrive over a real Zenoh
session on 127.0.0.1; stale data turns stale. Also `relay-gcs monitor` as its own process."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from companion import messages as m
from companion.clock import ManualClock
from companion.params import load_default_params
from companion.zenoh_session import ZenohOptions, open_session
from gcs_bridge.monitor.server import MonitorServer, ZenohFeed, map_json
from gcs_bridge.monitor.state import MonitorState, exact_link
from gcs_bridge.urban import load_default_map

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]
ROOT = Path(__file__).resolve().parent.parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def browser():
    if not (os.path.exists(CHROMIUM) or shutil.which("chromium")):
        pytest.skip("Debian chromium is not installed (run `make system-deps` as root)")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.skip("the playwright python package is not installed")
    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS, headless=True)
        try:
            yield b
        finally:
            b.close()


def _put_until(session, key: str, payload: bytes, page, selector_js: str, timeout_s: float = 15.0) -> None:
    """Publish (repeatedly, while the Zenoh link comes up) until the page shows the effect."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        session.put(key, payload)
        try:
            page.wait_for_function(selector_js, timeout=400)
            return
        except Exception:  # playwright TimeoutError: publish again
            continue
    raise AssertionError(f"page never satisfied {selector_js}")


def test_page_draws_buildings_and_follows_zenoh(browser):
    umap = load_default_map()
    params = load_default_params()
    clock = ManualClock(1000.0)
    gcs = (60.0, 60.0, 10.0)
    from companion.guidance import NoFlyZone
    from companion.no_fly import NoFlyZones

    zones = NoFlyZones("z.toml", ("depot",), (NoFlyZone(250.0, 150.0, 12.0),))
    st = MonitorState(clock, stale_s=3.0, gcs_xyz=gcs, link=exact_link(umap, params.feasible.r_com_max_m),
                      no_fly=zones)
    ep = f"tcp/127.0.0.1:{free_port()}"
    mission = "browser"
    with open_session(ZenohOptions(mode="peer", listen=(ep,))) as mon_s, open_session(
        ZenohOptions(mode="peer", connect=(ep,))
    ) as uav_s, MonitorServer(st, map_json(umap), port=0) as srv:
        feed = ZenohFeed(mon_s, mission, st)
        page = browser.new_page(viewport={"width": 1400, "height": 800})
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        requests: list[str] = []
        page.on("request", lambda r: requests.append(r.url))
        page.goto(srv.url)
        page.wait_for_function("window.monitorDebug && window.monitorDebug.updates > 0", timeout=15000)
        n = page.evaluate("window.monitorDebug.buildingsDrawn")
        assert n == umap.n_buildings == 853
        # the canvas really has building pixels on it (not just a counter)
        painted = page.evaluate("""() => { const c = document.getElementById('map');
            const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data; let k = 0;
            for (let i = 0; i < d.length; i += 16) if (d[i] > 60) k++; return k / (d.length / 16); }""")
        assert painted > 0.05
        assert page.inner_text("#uavnotes") == "no companion has reported yet"
        assert page.inner_text("#chain").strip().lower() == "unknown"

        # a convoy track and an engaged companion arrive over Zenoh
        tr = m.ConvoyTrackMsg(1, 10.0, (m.TrackPoint(9.0, 300.0, 200.0), m.TrackPoint(10.0, 305.0, 200.0)),
                              (m.TrackPoint(11.0, 310.0, 200.0),), True, "route:test")
        _put_until(uav_s, m.key_track(mission), m.encode_track(tr), page,
                   "document.getElementById('convoy').innerText.includes('fix ok')")
        stat = m.StatusMsg("u1", 1, 10.0, "engaged", autopilot="ardupilot", mode="GUIDED",
                           position_m=(250.0, 150.0, 70.0), course_rad=0.5,
                           orbit=(280.0, 180.0, 70.0, 45.0), in_area=True, leaves_area_in_horizon=False,
                           solve_ms=42.0, counters={"solver_fail": 1, "loiter_zone_held": 3,
                                                    "zones_flown": 1, "zones_gcs_seq": 0})
        _put_until(uav_s, m.key_status(mission, "u1"), m.encode_status(stat), page,
                   "document.querySelector('#uav-u1 .state') && "
                   "document.querySelector('#uav-u1 .state').innerText === 'engaged'")
        assert page.inner_text("#uav-u1 .solve") == "42 ms"
        # the monitor's own exact LOS check comes first; the companion's flag is shown where it disagrees
        los = st.snapshot()["uavs"][0]["in_area_los"]
        assert los in (True, False)
        assert page.inner_text("#uav-u1 .in_area") == ("yes" if los else "no companion: yes")
        assert page.inner_text("#uav-u1 .leaves") == "no (companion)"  # no plan: no LOS verdict
        assert "solver_fail=1" in page.inner_text("#uavs")
        assert "notices: loiter_zone_held=3" in page.inner_text("#uavs")
        # u1 reports a position inside the no-fly zone drawn on the map: flagged in its row
        assert "IN NO-FLY depot" in page.inner_text("#uav-u1")
        assert page.evaluate("window.monitorDebug.zonesDrawn") == 1
        # ...and really painted: red pixels on a ring inside the 12 m zone (the UAV marker sits
        # at its centre), whatever the zoom (drawn at least 6 px wide)
        red = page.evaluate("""() => { const c = document.getElementById('map');
            const [cx, cy, s] = window.monitorDebug.toCanvas(250, 150); const r = 0.8 * Math.max(6, 12 * s);
            const g = c.getContext('2d'); let k = 0;
            for (let i = 0; i < 16; i++) { const a = 2 * Math.PI * i / 16;
              const d = g.getImageData(Math.round(cx + r * Math.cos(a)), Math.round(cy + r * Math.sin(a)), 1, 1).data;
              if (d[0] > 120 && d[0] > 2 * d[1]) k++; }
            return k; }""")
        assert red >= 10, red
        # the GCS publishes a zone set (relay-gcs no-fly): drawn too, and u1, which reports
        # no GCS set flown, is flagged as not on it
        gset = m.NoFlyMsg(1, 5.0, NoFlyZones("g", ("school",), (NoFlyZone(350.0, 250.0, 20.0),)))
        _put_until(uav_s, m.key_no_fly(mission), m.encode_no_fly(gset), page,
                   "window.monitorDebug.zonesDrawn === 2")
        page.wait_for_function("document.getElementById('uavs').innerText.includes('NOT ON GCS SET 1')",
                               timeout=5000)
        assert "zones 1" in page.inner_text("#uavs")
        chain = st.snapshot()["chain"]["state"]
        assert chain in ("connected", "broken")
        page.wait_for_function(f"document.getElementById('chain').innerText.toLowerCase() === '{chain}'",
                               timeout=5000)
        # a relay point published on that zone, by a publisher that has not seen the GCS set
        from gcs_bridge.relay_point import RelayPoint, encode_relay_point, key_relay_point
        rp = RelayPoint(330.0, 250.0, 60.0, 45.0, 0.8, gcs, "test")
        _put_until(uav_s, key_relay_point(mission), encode_relay_point(rp), page,
                   "document.getElementById('relay').innerText.includes('loiter (330, 250)')")
        relay = page.inner_text("#relay")
        assert "CIRCLE CROSSES NO-FLY gcs:school" in relay and "NOT CHECKED AGAINST GCS SET 1" in relay

        # the companion degrades; a malformed status is counted, not shown
        uav_s.put(m.key_status(mission, "u1"), b"{garbage")
        deg = m.StatusMsg("u1", 2, 11.0, "degraded", reason="solver overrun: LVFG this cycle",
                          position_m=(252.0, 151.0, 70.0))
        _put_until(uav_s, m.key_status(mission, "u1"), m.encode_status(deg), page,
                   "document.querySelector('#uav-u1 .state').innerText === 'degraded'")
        assert "solver overrun" in page.inner_text("#uavs")
        page.wait_for_function("document.getElementById('counts').innerText.includes('status/json=1')",
                               timeout=5000)
        assert "STALE" not in page.inner_text("#uav-u1")

        # nothing more arrives: the monitor's clock moves on, and the page says stale
        clock.advance(10.0)
        page.wait_for_function("document.getElementById('uav-u1').innerText.includes('STALE')", timeout=5000)
        page.wait_for_function("document.getElementById('convoy').innerText.includes('STALE')", timeout=5000)
        page.wait_for_function("document.getElementById('chain').innerText.toLowerCase() === 'unknown'",
                               timeout=5000)
        feed.close()
        page.close()
    assert not errors, errors
    assert all(u.startswith(srv.url) for u in requests), [u for u in requests if not u.startswith(srv.url)]


def test_monitor_command_as_a_process(browser):
    """`relay-gcs monitor` in its own process: the page loads from it and shows a track."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen(
        [sys.executable, "-c", "import sys; from gcs_bridge.cli import main; sys.exit(main())",
         "monitor", "--port", "0", "--mission", "proc", "--gcs", "60,60", "--listen", ep,
         "--duration", "60"], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert "operator monitor for mission 'proc' on http://127.0.0.1:" in line, proc.stderr.read() if proc.poll() else line
        url = line.split(" on ", 1)[1].split(" ", 1)[0]
        page = browser.new_page()
        page.goto(url)
        page.wait_for_function("window.monitorDebug && window.monitorDebug.buildingsDrawn === 853", timeout=15000)
        with open_session(ZenohOptions(mode="peer", connect=(ep,))) as s:
            tr = m.ConvoyTrackMsg(1, 1.0, (m.TrackPoint(1.0, 400.0, 300.0),), (), False, "nmea:udp (GPS fix lost)")
            _put_until(s, m.key_track("proc"), m.encode_track(tr), page,
                       "document.getElementById('convoy').innerText.includes('FIX LOST')")
        with urllib.request.urlopen(url + "api/state", timeout=5) as r:
            snap = json.loads(r.read())
        assert snap["gcs"]["position"] == [60.0, 60.0, 10.0] and snap["track"]["fix_ok"] is False
        page.close()
    finally:
        proc.terminate()
        proc.wait(10)


def test_monitor_command_bad_input(capsys):
    from gcs_bridge.cli import main

    assert main(["monitor", "--gcs", "1,2,3,4"]) == 2
    assert "must be X,Y or X,Y,Z" in capsys.readouterr().err
    assert main(["monitor", "--map", "/nonexistent.geojson"]) == 2
    assert "cannot read map file" in capsys.readouterr().err
    assert main(["monitor", "--no-fly", "/nonexistent.toml"]) == 2
    assert "cannot read the no-fly zone file" in capsys.readouterr().err
