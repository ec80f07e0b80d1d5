"""CityJSON LoD1/LoD2 buildings -> footprints and heights."""

from __future__ import annotations

import json

import pytest

from gcs_bridge.urban import MapError, load_map


def _cube(x0, y0, w, h, base=0):
    """Vertices and a Solid (6 faces) of a w x w x h box at (x0, y0), integer coords."""
    v = [[x0, y0, base], [x0 + w, y0, base], [x0 + w, y0 + w, base], [x0, y0 + w, base]]
    v += [[x, y, base + h] for x, y, _ in v]
    faces = [[[0, 3, 2, 1]], [[4, 5, 6, 7]], [[0, 1, 5, 4]], [[1, 2, 6, 5]], [[2, 3, 7, 6]], [[3, 0, 4, 7]]]
    return v, faces


def _doc(scale=0.01):
    v1, f1 = _cube(100000, 200000, 1000, 1500, base=300)  # 10 m x 10 m x 15 m at (1000, 2000) m
    v2, f2 = _cube(103000, 200000, 500, 800, base=300)
    f2 = [[[i + 8 for i in ring] for ring in face] for face in f2]
    return {
        "type": "CityJSON", "version": "1.1",
        "transform": {"scale": [scale, scale, scale], "translate": [90000.0, 430000.0, 0.0]},
        "CityObjects": {
            "b1": {"type": "Building", "attributes": {"TerrainHeight": 3.0},
                   "geometry": [{"type": "Solid", "lod": "2", "boundaries": [f1]}]},
            "b2": {"type": "Building", "geometry": [{"type": "MultiSurface", "lod": "1", "boundaries": f2}]},
            "tree": {"type": "SolitaryVegetationObject", "geometry": []},
        },
        "vertices": v1 + v2,
    }


def test_cityjson_buildings(tmp_path):
    p = tmp_path / "city.json"
    p.write_text(json.dumps(_doc()))
    m = load_map(p)
    assert m.n_buildings == 2
    b1 = next(b for b in m.buildings if b.id == "b1")
    b2 = next(b for b in m.buildings if b.id == "b2")
    assert b1.height_m == pytest.approx(15.0)   # roof 18 m minus TerrainHeight 3 m
    assert b2.height_m == pytest.approx(8.0)    # no terrain attribute: max z - min z
    assert b1.polygon.area == pytest.approx(100.0)
    assert b2.polygon.area == pytest.approx(25.0)
    # shifted so the data's SW corner (floored to 10 m) is the local origin
    assert b1.polygon.bounds[:2] == pytest.approx((0.0, 0.0))
    assert b2.polygon.bounds[0] == pytest.approx(30.0)


def test_cityjson_errors(tmp_path):
    p = tmp_path / "bad.json"
    p.write_text(json.dumps({"type": "CityJSON", "CityObjects": {}}))
    with pytest.raises(MapError, match="'vertices' and 'CityObjects'"):
        load_map(p)
    d = _doc()
    d["CityObjects"] = {"t": {"type": "Road", "geometry": []}}
    p.write_text(json.dumps(d))
    with pytest.raises(MapError, match="no buildings"):
        load_map(p)
    d = _doc()
    d["CityObjects"]["b1"]["geometry"][0]["boundaries"] = [[[[0, 1, 99]]]]
    p.write_text(json.dumps(d))
    with pytest.raises(MapError, match="'b1': vertex index out of range"):
        load_map(p)


def test_cityjson_more_errors_and_drops(tmp_path):
    p = tmp_path / "c.json"
    d = _doc()
    d["vertices"] = [[0, 0], [1, 1]]
    p.write_text(json.dumps(d))
    with pytest.raises(MapError, match=r"not \[x, y, z\] numbers"):
        load_map(p)
    d = _doc()
    d["vertices"] = []
    p.write_text(json.dumps(d))
    with pytest.raises(MapError, match="no vertices"):
        load_map(p)
    d = _doc()
    d["CityObjects"]["b1"]["geometry"] = [{"type": "Solid", "lod": "2", "boundaries": []}]
    p.write_text(json.dumps(d))
    with pytest.raises(MapError, match="'b1': geometry has no surfaces"):
        load_map(p)
    d = _doc()  # a building of walls only (no roof/ground): no footprint area
    d["CityObjects"]["b1"]["geometry"][0]["boundaries"][0] = d["CityObjects"]["b1"]["geometry"][0]["boundaries"][0][2:]
    p.write_text(json.dumps(d))
    with pytest.raises(MapError, match="'b1': footprint has no area"):
        load_map(p)
    d = _doc()
    d["CityObjects"]["b1"]["attributes"]["TerrainHeight"] = 50.0  # roof below the terrain
    p.write_text(json.dumps(d))
    with pytest.warns(UserWarning, match="'b1': height .* not positive; dropped"):
        m = load_map(p)
    assert [b.id for b in m.buildings] == ["b2"]
