"""``relay-sim characterise --personality px4`` (the emulated PX4 in OFFBOARD flown by the
companion's real PX4 adapter) and ``--params-out`` (a params file with the suggested time
constants)."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import pytest

from companion.params import ParamsError, default_params_path, load_default_params, load_params
from sim.characterise_px4 import characterise_px4
from sim.cli import main as relay_sim
from sim.commands import characterise_cmd
from sim.commands.characterise_cmd import TAU_KEYS, params_with_taus, write_params_out

GOOD = {"tau_v_s": 0.86, "tau_wchi_s": 0.33, "tau_wgamma_s": 0.49}


def test_px4_path_characterisation_through_the_companion_adapter() -> None:
    res = characterise_px4(load_default_params())
    st = res["steps"]
    assert res["personality"] == "px4"
    for k, v in res["suggested_params"].items():
        assert math.isfinite(v) and 0.05 < v < 5.0, k
    # the adapter's speed loop holds the commanded speed (PX4 takes none in offboard)
    assert 0.8 < st["speed"]["gain"] < 1.2
    assert st["speed"]["settled"] == pytest.approx(24.0, abs=0.5)
    # its course-rate loop turns at the commanded rate, counter-clockwise = left wing down
    assert 0.8 < st["turn_rate"]["gain"] < 1.2
    assert st["roll"]["commanded"] < 0 and st["roll"]["settled"] < 0
    assert 0.1 < st["turn_rate"]["tau_s"] < 1.0
    # TurnRateLoop integrates the error of the command that stood (27 % / 20 % measured;
    # 55 % / 40 % when it charged a new command's error over the tick before)
    assert st["turn_rate"]["overshoot_pct"] < 40.0
    assert st["roll"]["overshoot_pct"] < 30.0
    assert st["climb"]["settled"] == pytest.approx(5.0, abs=0.8)  # envelope climb_max_m_s
    c = res["conditions"]
    assert c["adapter_refused"] == 0
    # attitude+thrust setpoints at ~10 Hz over the ~80 s flown; the priming before OFFBOARD
    # holds the aircraft's attitude too, so no position setpoint (a point PX4 would turn for)
    assert c["messages_to_vehicle"]["SET_ATTITUDE_TARGET"] > 500
    assert c["messages_to_vehicle"].get("SET_POSITION_TARGET_GLOBAL_INT", 0) == 0


def test_cli_px4_writes_json_and_a_loadable_params_file(tmp_path: Path) -> None:
    out, pout = tmp_path / "c.json", tmp_path / "tuned.toml"
    assert relay_sim(["characterise", "--personality", "px4", "--out", str(out),
                      "--params-out", str(pout)]) == 0
    data = json.loads(out.read_text())
    assert data["personality"] == "px4"
    sp = data["suggested_params"]
    tuned, base = load_params(pout), load_default_params()
    for k in TAU_KEYS:
        assert getattr(tuned.uav, k) == pytest.approx(sp[k], abs=6e-4)
    # nothing else changed: the same params once the three values are put back
    assert dataclasses.replace(tuned, source=base.source, uav=dataclasses.replace(
        tuned.uav, **{k: getattr(base.uav, k) for k in TAU_KEYS})) == base
    # comments and layout kept: only the three tau lines differ (plus a note on top)
    src = default_params_path().read_text().splitlines()
    new = pout.read_text().splitlines()
    assert new[0].startswith("# [uav] tau_* from relay-sim characterise --personality px4")
    changed = [a for a, b in zip(src, new[1:], strict=True) if a != b]
    assert [line.split("=")[0].strip() for line in changed] == list(TAU_KEYS)
    assert "# Table I: 1/3 s" in next(line for line in new if line.startswith("tau_v_s"))


def test_params_text_substitution_keeps_other_sections_and_refuses_bad_values() -> None:
    text = ("[nmpc]\ntau_v_s_like = 1\n[uav]\r\ntau_v_s = 0.5   # a comment\r\n"
            "tau_wchi_s=0.5\ntau_wgamma_s = 0.5\n[other]\ntau_v_s = 9\n")
    out = params_with_taus(text, GOOD)
    assert "tau_v_s = 0.860 # a comment\r\n" in out
    assert "tau_wchi_s=0.330\n" in out and "tau_wgamma_s = 0.490\n" in out
    assert out.endswith("[other]\ntau_v_s = 9\n")  # only [uav]'s lines
    for bad in (math.nan, math.inf, -0.2, 0.0, 1e-5):
        with pytest.raises(ValueError, match="not a usable time constant"):
            params_with_taus(text, {**GOOD, "tau_wgamma_s": bad})
    with pytest.raises(ValueError, match="no line of its own for tau_wchi_s"):
        params_with_taus("[uav]\ntau_v_s = 1\ntau_wgamma_s = 1\n", GOOD)
    with pytest.raises(ValueError, match="set twice"):
        params_with_taus("[uav]\ntau_v_s = 1\ntau_v_s = 1\n", GOOD)


def test_write_params_out_verifies_by_loading(tmp_path: Path) -> None:
    bad_src = tmp_path / "bad.toml"
    # the substitution succeeds but the file does not load (a missing section): nothing left
    bad_src.write_text("[uav]\ntau_v_s = 1\ntau_wchi_s = 1\ntau_wgamma_s = 1\n")
    out = tmp_path / "o.toml"
    with pytest.raises(ParamsError):
        write_params_out(bad_src, out, GOOD)
    assert not out.exists() and not list(tmp_path.glob("*.tmp"))
    write_params_out(default_params_path(), out, GOOD)
    assert load_params(out).uav.tau_v_s == pytest.approx(0.86)


def test_cli_refuses_a_nan_suggestion_and_writes_no_params(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str],
) -> None:
    real = characterise_cmd.characterise

    def no_climb_step(*a: object, **kw: object) -> dict[str, object]:
        res = real(*a, **kw)  # type: ignore[arg-type]
        res["suggested_params"]["tau_wgamma_s"] = math.nan  # as fit_step gives a flat response
        return res

    monkeypatch.setattr(characterise_cmd, "characterise", no_climb_step)
    pout = tmp_path / "p.toml"
    assert relay_sim(["characterise", "--out", str(tmp_path / "c.json"),
                      "--params-out", str(pout)]) == 2
    assert "tau_wgamma_s = nan s is not a usable time constant" in capsys.readouterr().err
    assert not pout.exists()


def test_cli_refuses_unusable_params_before_flying(tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    quoted = tmp_path / "quoted.toml"  # valid TOML, but not a line the substitution knows
    quoted.write_text(default_params_path().read_text().replace(
        "tau_wchi_s = 0.3333333333333333", '"tau_wchi_s" = 0.3333333333333333'))
    assert load_params(quoted).uav.tau_wchi_s == pytest.approx(1 / 3)
    out = tmp_path / "c.json"
    assert relay_sim(["characterise", "--params", str(quoted), "--params-out",
                      str(tmp_path / "p.toml"), "--out", str(out)]) == 2
    assert "no line of its own for tau_wchi_s" in capsys.readouterr().err
    assert relay_sim(["characterise", "--params", str(tmp_path / "none.toml"),
                      "--out", str(out)]) == 2
    assert "cannot read parameter file" in capsys.readouterr().err
    assert relay_sim(["characterise", "--personality", "px4", "--px4-stream-hz", "2",
                      "--out", str(out)]) == 2
    assert "stream rate" in capsys.readouterr().err
    assert not out.exists()
