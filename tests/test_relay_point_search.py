"""The intermediate relay point: search, chain connectivity, payload, and the command, on a
small synthetic city with the real orbit and LOS code (gcs_bridge.orbit / feasible)."""

from __future__ import annotations

import json
import math
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from shapely.geometry import Polygon

from companion.params import load_default_params
from companion.zenoh_session import ZenohOptions, open_session
from gcs_bridge.feasible import exact_visible
from gcs_bridge.relay_point import (
    RelayPoint,
    RelayPointError,
    RelaySearch,
    chain_connectivity,
    decode_relay_point,
    encode_relay_point,
    find_relay_point,
    follower_orbits,
    key_relay_point,
)
from gcs_bridge.routes import Route
from gcs_bridge.urban import Building, UrbanMap

ROOT = Path(__file__).resolve().parent.parent
BLOCKS = [  # (x0, y0, x1, y1, height): a tall block beside the GCS, low blocks along the street
    (40, -60, 70, 60, 35.0),
    (380, 30, 420, 60, 12.0), (440, 30, 480, 60, 15.0), (500, 30, 540, 60, 10.0),
    (380, -60, 420, -30, 14.0), (440, -60, 480, -30, 9.0), (500, -60, 540, -30, 13.0),
]
GCS = (0.0, 0.0, 10.0)


def city() -> UrbanMap:
    bs = tuple(Building(f"b{i}", h, Polygon([(a, b), (c, b), (c, d), (a, d)]))
               for i, (a, b, c, d, h) in enumerate(BLOCKS))
    return UrbanMap(bs, None, (-50.0, -150.0, 650.0, 150.0))


def street_route() -> Route:
    t = np.arange(0.0, 26.0, 1.0)
    return Route(t, 380.0 + 4.0 * t, np.zeros_like(t), "street")


@pytest.fixture(scope="module")
def setup():
    umap, params = city(), load_default_params()
    orbits = follower_orbits(umap, street_route(), params, 1.0)
    return umap, params, orbits


def test_followers_orbits_come_from_the_real_orbit_code(setup):
    _umap, params, orbits = setup
    assert orbits.ok.all() and len(orbits.t_s) == 26
    assert (orbits.h >= 15.0 + params.orbit.eps2_m - 1e-6).all()
    assert (orbits.r == params.orbit.r_d_m).all()


def test_relay_point_links_the_gcs_to_the_followers(setup):
    umap, params, orbits = setup
    r_com = params.feasible.r_com_max_m
    # the convoy is 380-480 m away: beyond range of the GCS, so no direct chain
    rp = find_relay_point(umap, GCS, orbits, params, RelaySearch(grid_step_m=25.0), route_name="street")
    assert rp.route == "street" and rp.radius_m == params.orbit.r_d_m
    assert rp.height_m >= umap.max_height_m + params.orbit.eps2_m
    assert np.hypot(rp.x_m - GCS[0], rp.y_m - GCS[1]) <= r_com
    assert exact_visible(umap, np.array(GCS), np.array([[rp.x_m, rp.y_m, rp.height_m]]), r_com)[0]
    assert rp.coverage > 0.6
    stats = chain_connectivity(umap, GCS, orbits, params, rp)
    assert stats.samples == 26 and stats.connected_direct == 0.0
    assert stats.followers_see_convoy == 1.0
    assert stats.connected_with_relay > 0.6
    assert 0.0 <= stats.connected_midpoint_relay <= 1.0


def test_a_relay_behind_the_tall_block_is_not_chosen(setup):
    umap, params, orbits = setup
    # only heights that the 35 m block beside the GCS could hide: the search still finds LOS
    rp = find_relay_point(umap, GCS, orbits, params, RelaySearch(grid_step_m=25.0, heights_m=(40.0,)))
    seg_ok = exact_visible(umap, np.array(GCS), np.array([[rp.x_m, rp.y_m, 40.0]]), 300.0)[0]
    assert seg_ok and rp.height_m == 40.0


def test_no_relay_point_errors(setup):
    umap, params, orbits = setup
    with pytest.raises(RelayPointError, match="farther than r_com_max"):
        find_relay_point(umap, (5000.0, 0.0, 10.0), orbits, params)
    with pytest.raises(RelayPointError, match="no loiter height"):
        find_relay_point(umap, GCS, orbits, params, RelaySearch(heights_m=(20.0,)))
    # a GCS antenna under a roof (inside the tall block) sees nothing
    with pytest.raises(RelayPointError, match="no candidate loiter point has LOS to the GCS"):
        find_relay_point(umap, (55.0, 0.0, 10.0), orbits, params)
    dead = type(orbits)(orbits.t_s, orbits.convoy_xy, orbits.cx, orbits.cy, orbits.h, orbits.r,
                        np.zeros_like(orbits.ok))
    with pytest.raises(RelayPointError, match="no feasible orbit anywhere"):
        find_relay_point(umap, GCS, dead, params)


def test_the_relay_circle_keeps_clear_of_no_fly_zones(setup):
    from companion.guidance import NoFlyZone

    umap, params, orbits = setup
    search = RelaySearch(grid_step_m=25.0)
    free = find_relay_point(umap, GCS, orbits, params, search)
    zone = NoFlyZone(free.x_m, free.y_m, 15.0)  # right on the point chosen without zones
    rp = find_relay_point(umap, GCS, orbits, params, search, no_fly=(zone,))
    pad = params.companion.no_fly_margin_m
    assert math.hypot(rp.x_m - zone.centre_x_m, rp.y_m - zone.centre_y_m) >= (
        rp.radius_m + zone.radius_m + pad)
    assert 0.0 < rp.coverage <= free.coverage  # a worse place, but still a relay
    with pytest.raises(RelayPointError, match="crosses a no-fly zone"):
        find_relay_point(umap, GCS, orbits, params, search,
                         no_fly=(NoFlyZone(GCS[0], GCS[1], 400.0),))


def test_relay_payload_roundtrip_and_rejections():
    rp = RelayPoint(1.0, 2.0, 60.0, 45.0, 0.5, (0.0, 0.0, 10.0), "r", 51.9, 4.4, 60.0)
    assert decode_relay_point(encode_relay_point(rp)) == rp
    assert key_relay_point("demo") == "convoy-relay/demo/relay/point"
    good = json.loads(encode_relay_point(rp))
    for bad in (b"{x", b"[]", json.dumps({**good, "version": 2}), json.dumps({**good, "x_m": "a"}),
                json.dumps({**good, "coverage": 1.5}), json.dumps({**good, "gcs_xyz": [0, 0]}),
                json.dumps({**good, "radius_m": 0})):
        with pytest.raises(RelayPointError):
            decode_relay_point(bad)


def _map_file(tmp_path: Path) -> Path:
    feats = [{"type": "Feature", "properties": {"height_m": h},
              "geometry": {"type": "Polygon", "coordinates": [[[a, b], [c, b], [c, d], [a, d], [a, b]]]}}
             for a, b, c, d, h in BLOCKS]
    doc = {"type": "FeatureCollection", "properties": {"frame": "local", "window_local": [-50, -150, 650, 150]},
           "features": feats}
    p = tmp_path / "city.geojson"
    p.write_text(json.dumps(doc))
    return p


def test_relay_point_command_computes_writes_and_publishes(tmp_path):
    route = tmp_path / "street.csv"
    route.write_text("t_s,x_m,y_m\n" + "".join(f"{t},{380 + 4 * t},0\n" for t in range(26)))
    out = tmp_path / "rp.json"
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        ep = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    got: list[RelayPoint] = []
    queried: list[RelayPoint] = []
    with open_session(ZenohOptions(mode="peer", listen=(ep,))) as z:
        z.declare_subscriber(key_relay_point("rp"), lambda smp: got.append(decode_relay_point(smp.payload.to_bytes())))
        proc = subprocess.Popen(
            [sys.executable, "-c", "import sys; from gcs_bridge.cli import main; sys.exit(main())",
             "relay-point", "--gcs", "0,0,10", "--route", str(route), "--map", str(_map_file(tmp_path)),
             "--out", str(out), "--publish", "--mission", "rp", "--count", "20", "--period", "0.1", "--step", "2",
             "--connect", ep], env=dict(os.environ, PYTHONPATH=str(ROOT)),
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            deadline = time.monotonic() + 120
            while not got and proc.poll() is None and time.monotonic() < deadline:
                time.sleep(0.05)
            # a late joiner asks instead of waiting for the next put
            for reply in z.get(key_relay_point("rp"), timeout=5.0):
                if reply.ok is not None:
                    queried.append(decode_relay_point(reply.ok.payload.to_bytes()))
            stdout, stderr = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
        proc_rc = proc.returncode
    assert proc_rc == 0, stderr
    assert "relay loiter point:" in stdout and "whole chain" in stdout
    doc = json.loads(out.read_text())
    assert doc["chain"]["connected_direct"] == 0.0 and doc["chain"]["connected_with_relay"] > 0.3
    assert got and got[-1].x_m == doc["relay_point"]["x_m"]
    assert queried and queried[0] == got[-1]


def test_relay_point_command_bad_input(capsys, tmp_path):
    from gcs_bridge.cli import main

    assert main(["relay-point", "--gcs", "a,b", "--case", "case1"]) == 2
    assert "must be X,Y or X,Y,Z" in capsys.readouterr().err
    assert main(["relay-point", "--gcs", "0,0", "--route", str(tmp_path / "no.csv")]) == 2
    assert "does not exist" in capsys.readouterr().err
    r = tmp_path / "r.csv"
    r.write_text("t_s,x_m,y_m\n0,0,0\n1,1,0\n")
    assert main(["relay-point", "--gcs", "0,0", "--route", str(r), "--grid", "0"]) == 2
    assert "--grid must be positive" in capsys.readouterr().err
    bad = tmp_path / "z.toml"
    bad.write_text("[[zone]]\nx_m = 1\nradius_m = 5\n")
    assert main(["relay-point", "--gcs", "0,0", "--route", str(r), "--no-fly", str(bad)]) == 2
    assert "needs lat_deg and lon_deg, or x_m and y_m" in capsys.readouterr().err
