"""``relay-sim characterise``: step-response figures of the emulated UAV."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from sim.cli import main as relay_sim
from sim.commands.characterise_cmd import characterise, fit_step


def test_fit_step_recovers_a_known_first_order_lag() -> None:
    tau = 0.7
    t = [k * 0.01 for k in range(1000)]
    y = [5.0 + 3.0 * (1.0 - math.exp(-tt / tau)) for tt in t]
    s = fit_step("x", "u", t, y, 8.0)
    assert s.tau_s == pytest.approx(tau, abs=0.02)
    assert s.gain == pytest.approx(1.0, abs=0.01)
    assert s.t90_s == pytest.approx(tau * math.log(10), abs=0.03)
    assert s.overshoot_pct == pytest.approx(0.0, abs=0.5)
    with pytest.raises(ValueError, match="too few"):
        fit_step("x", "u", [0.0], [1.0], 2.0)


def test_characterise_time_constants_near_the_nmpc_model() -> None:
    res = characterise()
    st = res["steps"]
    # turn rate and climb follow with time constants near the paper's 1/3 s
    assert 0.15 < st["turn_rate"]["tau_s"] < 0.6
    assert 0.8 < st["turn_rate"]["gain"] <= 1.05  # JSBSim turns at ~0.9 g tan(phi)/v
    # the climb is ArduPlane's TECS with its height-demand filter (TECS_HDEM_TCONST 3 s):
    # seconds, not the paper's 1/3 s; the ArduPlane adapter leads its altitude target for it
    assert 1.5 < st["climb"]["tau_s"] < 4.0
    assert st["climb"]["settled"] == pytest.approx(5.0, abs=0.6)  # TECS_CLMB_MAX
    assert 0.1 < st["roll"]["tau_s"] < 0.4
    # speed is limited by thrust and the speed-demand slew (3 m/s^2): slower, documented
    assert 0.6 < st["speed"]["tau_s"] < 3.0
    assert st["speed"]["settled"] == pytest.approx(24.0, abs=0.5)
    assert res["suggested_params"]["tau_wchi_s"] == st["turn_rate"]["tau_s"]


def test_characterise_cli_writes_json_and_refuses_bad_input(tmp_path: Path) -> None:
    out = tmp_path / "c.json"
    assert relay_sim(["characterise", "--out", str(out), "--speed-step", "-3"]) == 0
    data = json.loads(out.read_text())
    assert data["steps"]["speed"]["settled"] == pytest.approx(17.0, abs=0.6)
    assert relay_sim(["characterise", "--out", str(out), "--airspeed", "50"]) == 2
    assert relay_sim(["characterise", "--out", str(out), "--wind", "x"]) == 2
