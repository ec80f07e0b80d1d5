"""``relay-gcs feasible``: text, JSON, picture, bad inputs."""

from __future__ import annotations

import json

import pytest

from gcs_bridge.cli import main
from gcs_bridge.orbit import desired_orbit
from gcs_bridge.urban import load_default_map


def test_text_and_picture(tmp_path, capsys):
    out = tmp_path / "pic.png"
    assert main(["feasible", "--at", "530", "330", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "orbit: centre" in text and "height" in text and str(out) in text
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert out.stat().st_size > 20_000


def test_json_matches_the_api(tmp_path, capsys, params):
    assert main(["feasible", "--at", "530", "330", "--json", "--no-picture"]) == 0
    r = json.loads(capsys.readouterr().out)
    o = desired_orbit(load_default_map(), (530.0, 330.0), params)
    assert r["ok"] is True and r["picture"] is None
    assert r["height_m"] == pytest.approx(o.height_m, abs=1e-3)
    assert r["centre_x_m"] == pytest.approx(o.centre_x_m, abs=1e-3)
    assert r["radius_m"] == params.orbit.r_d_m
    assert r["height_with_inscribed_centre_m"] <= r["height_m"]
    assert 51.8 < r["centre_lat_deg"] < 52.0
    assert len(r["map_hash"]) == 64


def test_latlon_equals_local(capsys):
    umap = load_default_map()
    lat, lon, _ = umap.origin.to_geodetic([530.0, 330.0, 0.0])
    assert main(["feasible", "--latlon", str(float(lat)), str(float(lon)), "--json", "--no-picture"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["convoy_xy_m"] == pytest.approx([530.0, 330.0], abs=0.01)


def test_no_orbit_inside_a_building(tmp_path, capsys):
    assert main(["feasible", "--at", "500", "300", "--out", str(tmp_path / "x.png")]) == 1
    assert "inside a building" in capsys.readouterr().out
    assert (tmp_path / "x.png").is_file()


def test_bad_map_and_params(tmp_path, capsys):
    bad = tmp_path / "bad.geojson"
    bad.write_text("")
    assert main(["feasible", "--map", str(bad), "--at", "0", "0", "--no-picture"]) == 2
    assert "empty" in capsys.readouterr().err
    p = tmp_path / "p.toml"
    p.write_text("[feasible]\n")
    assert main(["feasible", "--params", str(p), "--at", "0", "0", "--no-picture"]) == 2
    assert "missing section" in capsys.readouterr().err
    assert main(["feasible", "--at", "nan", "0", "--no-picture"]) == 2
    assert "not finite" in capsys.readouterr().err
    assert main(["feasible", "--at", "530", "330", "--out", str(tmp_path / "no" / "such" / "x.png")]) == 2
    assert "cannot write picture" in capsys.readouterr().err


def test_latlon_needs_an_origin(tmp_path, capsys):
    m = tmp_path / "local.geojson"
    m.write_text(json.dumps({"type": "FeatureCollection", "properties": {"frame": "local"}, "features": [
        {"type": "Feature", "properties": {"height_m": 5},
         "geometry": {"type": "Polygon", "coordinates": [[[0, 0], [10, 0], [10, 10], [0, 0]]]}}]}))
    assert main(["feasible", "--map", str(m), "--latlon", "51.9", "4.4", "--no-picture"]) == 2
    assert "origin" in capsys.readouterr().err
