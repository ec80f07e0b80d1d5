"""Route files: CSV (local and WGS84), GeoJSON LineStrings, and every rejection path."""

from __future__ import annotations

import json

import numpy as np
import pytest

from companion.frames import GeoOrigin
from gcs_bridge import routes
from gcs_bridge.routes import Route, RouteError, builtin_route, load_route

ORIGIN = GeoOrigin(51.9037117, 4.4484964, 0.0)


def _csv(tmp_path, text, name="r.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_local_csv_interpolates_and_holds_at_ends(tmp_path):
    p = _csv(tmp_path, "# a drive\nt_s,x_m,y_m\n10,0,0\n12,10,0\n14,10,10\n")
    r = load_route(p)
    assert r.name == "r"
    np.testing.assert_allclose(r.t_s, [0, 2, 4])  # times re-based to 0
    np.testing.assert_allclose(r.position_at(1.0), [5.0, 0.0])
    np.testing.assert_allclose(r.position_at(3.0), [10.0, 5.0])
    np.testing.assert_allclose(r.position_at(-5.0), [0.0, 0.0])
    np.testing.assert_allclose(r.position_at(99.0), [10.0, 10.0])
    assert r.duration_s == 4.0 and r.length_m == pytest.approx(20.0)
    s = r.sample(1.0)
    assert s.shape == (5, 3) and s[2, 1] == pytest.approx(10.0)


def test_column_order_and_extra_columns(tmp_path):
    p = _csv(tmp_path, "y_m,speed,t_s,x_m\n0,1,0,0\n3,1,1,4\n")
    r = load_route(p)
    np.testing.assert_allclose(r.position_at(1.0), [4.0, 3.0])


def test_wgs84_csv_converts_through_the_origin(tmp_path):
    enu = np.array([[0.0, 0.0, 0.0], [50.0, 20.0, 0.0], [100.0, 80.0, 0.0]])
    lat, lon, _ = ORIGIN.to_geodetic(enu)
    lines = ["t_s,lat_deg,lon_deg"] + [f"{i * 10},{a:.9f},{o:.9f}" for i, (a, o) in enumerate(zip(lat, lon))]
    r = load_route(_csv(tmp_path, "\n".join(lines)), origin=ORIGIN)
    np.testing.assert_allclose(r.xy, enu[:, :2], atol=0.01)


def test_wgs84_csv_alt_column_names(tmp_path):
    r = load_route(_csv(tmp_path, "t_s,lat,lon\n0,51.9037117,4.4484964\n10,51.904,4.449\n"), origin=ORIGIN)
    assert r.xy[0] == pytest.approx([0.0, 0.0], abs=1e-6)
    assert r.x_m[1] > 0 and r.y_m[1] > 0


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("", "empty route file"),
        ("a,b,c\n1,2,3\n", "must name t_s,x_m,y_m"),
        ("t_s,x_m,y_m\n0,0,0\n1,abc,0\n", r"row 3 .* is not 3 numbers"),
        ("t_s,x_m,y_m\n0,0,0\n1,2\n", "row 3"),
        ("t_s,x_m,y_m\n0,0,0\n", "at least 2 points"),
        ("t_s,x_m,y_m\n0,0,0\n1,nan,0\n", "row 3 has a non-finite value"),
        ("t_s,x_m,y_m\n0,0,0\n2,1,0\n1,2,0\n", r"strictly increase, but row 4 has t_s=1"),
        ("t_s,x_m,y_m\n0,0,0\n1,1,0\n1,2,0\n", "strictly increase"),
        ("t_s,x_m,y_m\n0,0,0\n1,5,0\n2,300,0\n", r"jump of 295.0 m in 1 s at row 4"),
        ("t_s,lat_deg,lon_deg\n0,95,4\n1,95,4\n", "out of range"),
    ],
)
def test_bad_csv_is_a_clear_error(tmp_path, text, match):
    with pytest.raises(RouteError, match=match):
        load_route(_csv(tmp_path, text), origin=ORIGIN)


def test_binary_garbage_and_missing_file_and_unknown_suffix(tmp_path):
    p = tmp_path / "g.csv"
    p.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(RouteError, match="cannot read"):
        load_route(p)
    with pytest.raises(RouteError, match="does not exist"):
        load_route(tmp_path / "nope.csv")
    q = tmp_path / "r.txt"
    q.write_text("t_s,x_m,y_m\n0,0,0\n1,1,1\n")
    with pytest.raises(RouteError, match="unknown route format"):
        load_route(q)


def test_max_speed_is_configurable(tmp_path):
    p = _csv(tmp_path, "t_s,x_m,y_m\n0,0,0\n1,15,0\n")
    assert load_route(p).length_m == 15.0
    with pytest.raises(RouteError, match="at most 10 m/s"):
        load_route(p, max_speed_m_s=10.0)


def _geo(tmp_path, obj, name="r.geojson"):
    p = tmp_path / name
    p.write_text(json.dumps(obj))
    return p


def test_local_geojson_is_played_at_the_convoy_speed(tmp_path):
    feat = {"type": "Feature", "properties": {"frame": "local"},
            "geometry": {"type": "LineString", "coordinates": [[0, 0], [30, 0], [30, 0], [30, 40]]}}
    r = load_route(_geo(tmp_path, {"type": "FeatureCollection", "features": [feat]}), speed_m_s=5.0)
    np.testing.assert_allclose(r.t_s, [0.0, 6.0, 14.0])  # the repeated vertex is dropped
    np.testing.assert_allclose(r.position_at(10.0), [30.0, 20.0])


def test_wgs84_geojson_uses_lon_lat_order(tmp_path):
    enu = np.array([[0.0, 0.0, 0.0], [100.0, 0.0, 0.0], [100.0, 100.0, 0.0]])
    lat, lon, _ = ORIGIN.to_geodetic(enu)
    geom = {"type": "LineString", "coordinates": [[float(o), float(a)] for a, o in zip(lat, lon)]}
    r = load_route(_geo(tmp_path, geom), speed_m_s=10.0, origin=ORIGIN)
    np.testing.assert_allclose(r.xy, enu[:, :2], atol=0.01)
    assert r.duration_s == pytest.approx(20.0, abs=0.01)


@pytest.mark.parametrize(
    ("obj", "match"),
    [
        ([1, 2], "not a GeoJSON object"),
        ({"type": "Point", "coordinates": [0, 0]}, "is not a LineString"),
        ({"type": "FeatureCollection", "features": []}, "exactly one LineString feature, found 0"),
        ({"type": "LineString", "coordinates": [[0, 0], ["a", 1]]}, "number pairs"),
        ({"type": "LineString", "coordinates": [[0, 0]]}, "at least 2 points"),
        ({"type": "LineString", "coordinates": [[0, 0], [0, 0]]}, "no length"),
        ({"type": "LineString", "coordinates": [[500, 0], [600, 0]]}, "not WGS84"),
        ({"type": "LineString", "coordinates": "x"}, "no coordinate list"),
    ],
)
def test_bad_geojson_is_a_clear_error(tmp_path, obj, match):
    with pytest.raises(RouteError, match=match):
        load_route(_geo(tmp_path, obj), origin=ORIGIN)


def test_unparseable_geojson_and_bad_speed(tmp_path):
    p = tmp_path / "r.geojson"
    p.write_text("{not json")
    with pytest.raises(RouteError, match="not readable JSON"):
        load_route(p)
    good = _geo(tmp_path, {"type": "LineString", "properties": {"frame": "local"},
                           "coordinates": [[0, 0], [1, 0]]}, "g.geojson")
    for bad in (0.0, -1.0, float("nan"), 100.0):
        with pytest.raises(RouteError, match="convoy speed"):
            load_route(good, speed_m_s=bad)


def test_route_dataclass_validates_itself():
    with pytest.raises(RouteError, match="strictly increase"):
        Route(np.array([0.0, 0.0]), np.zeros(2), np.zeros(2))


def test_builtin_route_names(monkeypatch, tmp_path):
    with pytest.raises(RouteError, match="must be letters"):
        builtin_route("../etc/passwd")
    monkeypatch.setattr(routes, "ROUTES_DIR", tmp_path)
    (tmp_path / "mine.csv").write_text("t_s,x_m,y_m\n0,0,0\n1,1,1\n")
    assert routes.builtin_routes() == ["mine"]
    assert builtin_route("mine").length_m == pytest.approx(2**0.5)
    with pytest.raises(RouteError, match=r"no built-in route 'case9' \(available: mine\)"):
        builtin_route("case9")


@pytest.mark.parametrize("case", ["case1", "case2", "case3"])
def test_shipped_case_routes_load(case):
    if case not in routes.builtin_routes():
        pytest.skip(f"{case}.csv not shipped yet (the simulator area creates it)")
    r = builtin_route(case)
    assert r.t_s[0] == 0.0 and r.duration_s > 10.0
    assert np.isfinite(r.xy).all()
