"""Map loading: the default map, WGS84 projection, bad inputs, repairs, the map hash."""

from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest

from companion.frames import GeoOrigin
from gcs_bridge.urban import MapError, MapWarning, default_map_path, load_default_map, load_map


def _fc(features, **props):
    return {"type": "FeatureCollection", "properties": props, "features": features}


def _feat(coords, height=10.0, kind="Polygon", fid="f", **extra):
    props = {"height_m": height, **extra}
    if height is None:
        props.pop("height_m")
    return {"type": "Feature", "id": fid, "properties": props,
            "geometry": {"type": kind, "coordinates": coords}}


SQUARE = [[[0, 0], [10, 0], [10, 10], [0, 10], [0, 0]]]


def _write(tmp_path, doc, name="m.geojson"):
    p = tmp_path / name
    p.write_text(doc if isinstance(doc, str) else json.dumps(doc))
    return p


def test_default_map_loads_with_provenance():
    m = load_default_map()
    assert default_map_path().is_file()
    assert m.n_buildings == 853
    assert m.bounds == (0.0, 0.0, 1060.0, 650.0)
    assert 37.0 < m.max_height_m < 39.0
    assert m.origin is not None and abs(m.origin.lat_deg - 51.9037117) < 1e-9
    assert "source_attribution" in m.properties
    assert len(m.map_hash) == 64


def test_map_hash_ignores_formatting_but_not_geometry(tmp_path):
    doc = _fc([_feat(SQUARE, 12.0, fid="a"), _feat([[[20, 0], [30, 0], [30, 10], [20, 0]]], 5.0, fid="b")],
              frame="local")
    h1 = load_map(_write(tmp_path, doc, "a.geojson")).map_hash
    doc2 = dict(doc, features=list(reversed(doc["features"])))
    h2 = load_map(_write(tmp_path, json.dumps(doc2, indent=3), "b.geojson")).map_hash
    assert h1 == h2
    doc3 = json.loads(json.dumps(doc))
    doc3["features"][0]["properties"]["height_m"] = 12.5
    assert load_map(_write(tmp_path, doc3, "c.geojson")).map_hash != h1


def test_holes_and_multipolygons(tmp_path):
    ring = [[0, 0], [30, 0], [30, 30], [0, 30], [0, 0]]
    hole = [[10, 10], [10, 20], [20, 20], [20, 10], [10, 10]]
    doc = _fc([_feat([ring, hole], 10.0, fid="court"),
               _feat([[[[40, 0], [50, 0], [50, 10], [40, 0]]], [[[60, 0], [70, 0], [70, 10], [60, 0]]]],
                     8.0, kind="MultiPolygon", fid="two")], frame="local")
    m = load_map(_write(tmp_path, doc))
    assert m.n_buildings == 3
    assert m.buildings[0].polygon.area == pytest.approx(800.0)
    # the courtyard is not inside the building
    assert m.building_at(np.array([[15.0, 15.0], [5.0, 5.0]])).tolist() == [-1, 0]


def test_wgs84_is_projected_about_the_stated_origin(tmp_path):
    org = GeoOrigin(51.9, 4.45)
    # a 10 m x 10 m square 100 m east, 50 m north of the origin
    enu = np.array([[100, 50, 0], [110, 50, 0], [110, 60, 0], [100, 60, 0], [100, 50, 0]], float)
    lat, lon, _ = org.to_geodetic(enu)
    ring = [[float(lo), float(la)] for la, lo in zip(lat, lon)]
    doc = _fc([_feat([ring], 9.0)], origin={"lat_deg": 51.9, "lon_deg": 4.45})
    m = load_map(_write(tmp_path, doc))
    b = m.buildings[0].polygon
    assert b.area == pytest.approx(100.0, rel=1e-4)
    assert b.bounds == pytest.approx((100, 50, 110, 60), abs=0.01)
    assert m.origin == org
    # no origin stated: the SW corner of the data, with a warning
    doc.pop("properties")
    with pytest.warns(MapWarning, match="no origin stated"):
        m2 = load_map(_write(tmp_path, doc, "n.geojson"))
    assert m2.buildings[0].polygon.bounds[:2] == pytest.approx((0.0, 0.0), abs=0.01)


@pytest.mark.parametrize(
    "doc, match",
    [
        ("", "empty"),
        ("   \n", "empty"),
        ("{not json", "not valid JSON"),
        ("[1, 2]", "expected a GeoJSON object"),
        (_fc([], frame="local"), "no buildings"),
        ({"type": "Topology"}, "FeatureCollection or Feature"),
        (_fc([_feat(SQUARE, None, fid="h")], frame="local"), r"feature 0 \(id 'h'\): missing 'height_m'"),
        (_fc([_feat(SQUARE, -3.0, fid="neg")], frame="local"), r"'neg'\): height_m is negative"),
        (_fc([_feat(SQUARE, "tall")], frame="local"), "height_m must be a number"),
        (_fc([_feat(SQUARE, 5.0), _feat(SQUARE, True, fid="bool")], frame="local"), r"feature 1 .*must be a number"),
        (_fc([_feat([[[0, 0], [1, 1]]])], frame="local"), "fewer than 3 distinct points"),
        (_fc([_feat([[[0, 0], [5, 0], [10, 0], [0, 0]]])], frame="local"), "degenerate|cannot be repaired"),
        (_fc([_feat([[0, 0]], kind="Point")], frame="local"), "geometry type 'Point' is not a footprint"),
        (_fc([{"type": "Feature", "properties": {"height_m": 3}, "geometry": None}], frame="local"), "has no geometry"),
        (_fc([_feat([[[0, 0], [1, "x"], [1, 1], [0, 0]]])], frame="local"), "not numbers"),
        (_fc([_feat([[[0, 0], [1, 0], [1, None], [0, 0]]])], frame="local"), "not numbers|NaN"),
        (_fc([_feat(SQUARE)], frame="mercator"), "unknown 'frame'"),
        ({"type": "FeatureCollection", "features": {"a": 1}}, "'features' must be a list"),
        (_fc([{"type": "Point"}], frame="local"), "feature 0: not a GeoJSON Feature"),
        (_fc([_feat([], kind="Polygon")], frame="local"), "empty polygon in Polygon"),
        (_fc([_feat([[]], kind="MultiPolygon")], frame="local"), "empty polygon in MultiPolygon"),
        (_fc([_feat([[1, 2, 3]])], frame="local"), r"not a list of \[x, y\]"),
        (_fc([_feat([[[0, 0], [0, 1], [1, 1], [1, np.inf], [0, 0]]])], frame="local"), "NaN or infinite|not finite"),
        (_fc([_feat(SQUARE)], frame="local", origin={"lat_deg": 95.0, "lon_deg": 4.0}), "stated origin is not valid"),
        (_fc([_feat(SQUARE)], frame="local", origin={"lat": 51.0}), "stated origin is not valid"),
    ],
)
def test_bad_inputs_name_the_feature_and_why(tmp_path, doc, match):
    with pytest.raises(MapError, match=match):
        load_map(_write(tmp_path, doc))


def test_nan_height_is_refused(tmp_path):
    p = tmp_path / "nan.geojson"
    p.write_text(json.dumps(_fc([_feat(SQUARE, 5.0), _feat(SQUARE, math.nan, fid="n")], frame="local")))
    with pytest.raises(MapError, match=r"feature 1 \(id 'n'\): height_m is NaN"):
        load_map(p)


def test_missing_file_is_a_map_error(tmp_path):
    with pytest.raises(MapError, match="cannot read"):
        load_map(tmp_path / "nope.geojson")


def test_geographic_crs_given_as_metres(tmp_path):
    ring = [[4.4485, 51.9037], [4.4486, 51.9037], [4.4486, 51.9038], [4.4485, 51.9038], [4.4485, 51.9037]]
    doc = _fc([_feat([ring])], frame="local")
    with pytest.raises(MapError, match="look like degrees"):
        load_map(_write(tmp_path, doc))
    legacy = dict(_fc([_feat([ring])]), crs={"type": "name", "properties": {"name": "EPSG:28992"}})
    with pytest.raises(MapError, match="look like degrees"):
        load_map(_write(tmp_path, legacy, "legacy.geojson"))


def test_metres_read_as_wgs84(tmp_path):
    with pytest.raises(MapError, match="outside"):
        load_map(_write(tmp_path, _fc([_feat([[[200, 0], [300, 0], [300, 100], [200, 0]]])])))
    with pytest.raises(MapError, match="degrees"):
        load_map(_write(tmp_path, _fc([_feat([[[0, 0], [10, 0], [10, 10], [0, 0]]])]), "s.geojson"))


def test_repairs_warn(tmp_path):
    bowtie = [[[0, 0], [10, 10], [10, 0], [0, 10], [0, 0]]]
    unclosed = [[[20, 0], [30, 0], [30, 10], [20, 10]]]
    doc = _fc([_feat(bowtie, 8.0, fid="bow"), _feat(unclosed, 6.0, fid="open"), _feat(SQUARE, 0.0, fid="flat")],
              frame="local")
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        m = load_map(_write(tmp_path, doc))
    text = " | ".join(str(x.message) for x in w)
    assert "'bow'" in text and "repaired" in text
    assert "'open'" in text and "not closed" in text
    assert "'flat'" in text and "dropped" in text
    assert all(b.polygon.is_valid for b in m.buildings)
    assert sum(b.polygon.area for b in m.buildings if b.id.startswith("0")) == pytest.approx(50.0)
    assert len(m.warnings) == 3


def test_the_real_map_in_wgs84_gives_the_same_orbits(tmp_path, params):
    """Round trip through companion.frames: the district written as WGS84 lon/lat about its
    origin loads back to the same local geometry and the same orbits."""
    from gcs_bridge.orbit import desired_orbits

    local = load_default_map()
    org = local.origin
    doc = json.loads(default_map_path().read_text())
    for f in doc["features"]:
        for ring in f["geometry"]["coordinates"]:
            a = np.asarray(ring, dtype=float)
            lat, lon, _ = org.to_geodetic(np.column_stack([a, np.zeros(len(a))]))
            ring[:] = np.column_stack([lon, lat]).tolist()
    props = {k: v for k, v in doc["properties"].items() if k not in ("local_frame", "window_local")}
    doc["properties"] = props | {"origin": {"lat_deg": org.lat_deg, "lon_deg": org.lon_deg}}
    geo = load_map(_write(tmp_path, doc, "wgs84.geojson"))
    assert geo.n_buildings == local.n_buildings
    assert geo.origin == org
    a, b = local.buildings[100].polygon, geo.buildings[100].polygon
    assert np.allclose(np.asarray(a.exterior.coords), np.asarray(b.exterior.coords), atol=1e-4)
    xy = np.array([[530.0, 330.0], [300.0, 400.0], [800.0, 200.0]])
    o1 = desired_orbits(local, xy, params, allow_outside=True)
    o2 = desired_orbits(geo, xy, params, allow_outside=True)
    assert np.array_equal(o1.ok, o2.ok)
    assert np.allclose(o1.height_m, o2.height_m, equal_nan=True)
    assert np.allclose(o1.centre_xy_m, o2.centre_xy_m, atol=0.01, equal_nan=True)


def test_urban_map_api_guards():
    from gcs_bridge.urban import UrbanMap
    from gcs_bridge.urban.synthetic import box_map

    with pytest.raises(ValueError, match="at least one building"):
        UrbanMap((), None, (0.0, 0.0, 1.0, 1.0))
    m = box_map([(0, 0, 10, 10, 5.0), (20, 0, 30, 10, 7.0)])
    with pytest.raises(ValueError, match="one finite, non-negative value per building"):
        m.with_heights(np.array([1.0]))
    with pytest.raises(ValueError, match="one finite, non-negative value per building"):
        m.with_heights(np.array([1.0, -2.0]))
    m2 = m.with_heights(np.array([5.0, 9.0]))
    assert m2.max_height_m == 9.0 and m2.map_hash != m.map_hash
    assert m.roof_above(np.array([[5.0, 5.0], [25.0, 5.0], [15.0, 5.0]])).tolist() == [5.0, 7.0, 0.0]
