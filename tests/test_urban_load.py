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
