from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path

import pytest

from companion.params import ParamsError, load_params, params_from_mapping

ROOT = Path(__file__).resolve().parent.parent
DEFAULT = ROOT / "params" / "default.toml"


def _data() -> dict:
    return tomllib.loads(DEFAULT.read_text())


def test_default_matches_table_one(params):
    assert params.uav.v0_m_s == 20.0 and params.uav.v_max_m_s == 10.0
    assert params.orbit.r_d_m == 45.0 and params.nmpc.r_c_m == 50.0
    assert params.uav.w_chi_max_rad_s == 0.6 and params.uav.w_gamma_max_rad_s == 0.15
    assert params.nmpc.horizon == 6 and params.nmpc.ts_s == 0.5
    assert params.nmpc.q_r == pytest.approx(params.nmpc.p_r / params.nmpc.horizon)
    assert params.feasible.r_com_max_m == 300.0


def test_paper_params_are_table_one_weights_and_otherwise_the_defaults(params):
    paper = load_params(ROOT / "params" / "paper.toml")
    w = paper.nmpc
    assert (w.p_r, w.p_d, w.p_h, w.r_v, w.r_wchi, w.r_wgamma) == (200.0, 400.0, 2000.0, 100.0, 50.0, 10.0)
    assert (w.q_r, w.q_d, w.q_h) == pytest.approx((w.p_r / 6, w.p_d / 6, w.p_h / 6))
    assert w.climb_preview_s == 0.0
    # the defaults differ from it in these NMPC settings only: the climb preview, 3x radius
    # weights and 1/5 of the turn-rate effort (docs/guidance.md, "Weights", session 6)
    keep = {"climb_preview_s", "p_r", "q_r", "r_wchi"}
    d = params.nmpc
    assert (d.p_r, d.q_r, d.r_wchi) == pytest.approx((3 * w.p_r, 3 * w.q_r, w.r_wchi / 5))
    assert paper.uav == params.uav and paper.tables == params.tables
    for f in dataclasses.fields(w):
        if f.name not in keep:
            assert getattr(w, f.name) == getattr(params.nmpc, f.name), f.name


def test_unknown_key_names_file_section_and_key(tmp_path):
    text = DEFAULT.read_text().replace("[uav]\n", "[uav]\nbogus_m = 3.0\n")
    f = tmp_path / "p.toml"
    f.write_text(text)
    with pytest.raises(ParamsError, match=r"p\.toml \[uav\]: unknown key 'bogus_m'"):
        load_params(f)


def test_missing_key(tmp_path):
    text = "\n".join(ln for ln in DEFAULT.read_text().splitlines() if not ln.startswith("tau_v_s"))
    f = tmp_path / "p.toml"
    f.write_text(text)
    with pytest.raises(ParamsError, match=r"\[uav\]: missing key 'tau_v_s'"):
        load_params(f)


@pytest.mark.parametrize(
    ("section", "key", "value", "msg"),
    [
        ("uav", "v0_m_s", "fast", "must be a number"),
        ("uav", "v0_m_s", -1.0, "must be > 0"),
        ("uav", "v0_m_s", float("nan"), "must be finite"),
        ("nmpc", "horizon", 2.5, "must be an integer"),
        ("nmpc", "solver", "magic", "'sqpmethod' or 'ipopt'"),
        ("mission", "name", "a/b", "Zenoh key chunk"),
        ("orbit", "h_max_m", 10.0, "h_max_m must be above h_min_m"),
        ("uav", "v_max_m_s", 25.0, "v_max_m_s must be below v0_m_s"),
        ("nmpc", "climb_preview_s", -1.0, r"in \[0, 30\] s"),
        ("nmpc", "climb_preview_s", 31.0, r"in \[0, 30\] s"),
        ("nmpc", "climb_preview_rate_m_s", 0.0, "must be > 0"),
        ("companion", "no_fly_margin_m", -1.0, r"in \[0, 200\] m"),
        ("companion", "no_fly_margin_m", 250.0, r"in \[0, 200\] m"),
        ("companion", "ardupilot_altitude_lead_s", 0.0, r"in \(0, 10\] s"),
    ],
)
def test_bad_values(section, key, value, msg):
    data = _data()
    data[section][key] = value
    with pytest.raises(ParamsError, match=msg):
        params_from_mapping(data, "x.toml")


def test_missing_and_unknown_section():
    data = _data()
    del data["nmpc"]
    with pytest.raises(ParamsError, match=r"missing section \[nmpc\]"):
        params_from_mapping(data)
    data = _data()
    data["extra"] = {}
    with pytest.raises(ParamsError, match=r"unknown section \[extra\]"):
        params_from_mapping(data)


def test_unreadable_and_invalid_toml(tmp_path):
    with pytest.raises(ParamsError, match="cannot read"):
        load_params(tmp_path / "nope.toml")
    f = tmp_path / "bad.toml"
    f.write_text("[uav\n")
    with pytest.raises(ParamsError, match="not valid TOML"):
        load_params(f)


def test_hash_stable_and_sensitive(params):
    data = _data()
    assert params_from_mapping(data).hash() == params.hash()
    data["orbit"]["r_d_m"] = 46.0
    other = params_from_mapping(data)
    assert other.hash() != params.hash()
    assert other.hash("nmpc") == params.hash("nmpc")


def test_packaged_default_is_the_params_file():
    """The wheel ships companion/data/default.toml (a link to params/default.toml), so a
    board installed with pip has the same defaults as the source tree."""
    packaged = ROOT / "companion" / "data" / "default.toml"
    assert packaged.read_bytes() == DEFAULT.read_bytes()
    assert load_params(packaged).hash() == load_params(DEFAULT).hash()
