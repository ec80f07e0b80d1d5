"""The PX4 parameters `relay-companion preflight` checks, one verdict line each: every check's
PASS and its FAIL/WARN fed by a bad value from a stand-in autopilot (real pymavlink over UDP on
127.0.0.1), and the whole command against the SITL emulator's PX4 personality (stock PX4
defaults: WARN on COM_OBL_RC_ACT 0; all PASS with a fit setup)."""

from __future__ import annotations

import math

import pytest

from companion.preflight import FAIL, PASS, PX4_RULES, WARN, check_autopilot
from tests.deploy_support import StandInAutopilot
from tests.test_preflight_cmd import ALL_PASS, preflight
from tests.test_preflight_emulator import emulator

# A PX4 fit for the default envelope (airspeed 12-30 m/s, bank 50 deg, climb 5 m/s)
FIT_PX4 = {"COM_OF_LOSS_T": 1.0, "COM_OBL_RC_ACT": 5.0, "FW_AIRSPD_MIN": 10.0,
           "FW_AIRSPD_MAX": 30.0, "FW_AIRSPD_STALL": 7.0, "FW_AIRSPD_TRIM": 15.0, "FW_R_LIM": 50.0,
           "FW_P_LIM_MAX": 30.0}


def px4_check(params, ap_params: dict[str, float]):
    with StandInAutopilot("px4", params=ap_params, version=(1, 15, 2)) as ap:
        c = check_autopilot(ap.url, params, "px4", timeout_s=1.5)
        asked = list(ap.requests)
    return c, asked


def item(c, name: str) -> tuple[str, str]:
    found = [(v, t) for v, t in c.items if t.startswith(name + " ")]
    assert len(found) == 1, c.items
    return found[0]


def test_fit_px4_passes_every_parameter(params):
    c, asked = px4_check(params, FIT_PX4)
    assert c.verdict == PASS and c.ok, (c.problems, c.items)
    assert [t.split()[0] for _, t in c.items] == [r.name for r in PX4_RULES]  # one line each
    assert {v for v, _ in c.items} == {PASS}
    assert set(FIT_PX4) <= set(asked)
    assert item(c, "FW_AIRSPD_STALL")[1].startswith(
        "FW_AIRSPD_STALL = 7 m/s x sqrt(load factor 1.56 at bank_max 50 deg) = 8.7 m/s <= ")
    assert "at or above 24.6 deg" in item(c, "FW_P_LIM_MAX")[1]  # asin(5 / 12)
    assert c.data["params"]["COM_OBL_RC_ACT"] == 5.0


@pytest.mark.parametrize(
    ("change", "verdict", "reason"),
    [
        ({"COM_OF_LOSS_T": 0.2}, FAIL, "not longer than two setpoint periods (0.2 s at the "
                                       "adapter's 10 Hz): one late setpoint drops OFFBOARD; set "
                                       "COM_OF_LOSS_T = 1"),
        ({"COM_OF_LOSS_T": 0.0}, FAIL, "one late setpoint drops OFFBOARD"),
        ({"COM_OF_LOSS_T": 2.5}, FAIL, "flown for 2.5 s before PX4 fails safe (at most 2 s)"),
        ({"COM_OBL_RC_ACT": 0.0}, WARN, "Position mode: a manual mode, the plane flies on the RC "
                                        "sticks"),
        ({"COM_OBL_RC_ACT": 2.0}, WARN, "Stabilized: a manual mode"),
        ({"COM_OBL_RC_ACT": 4.0}, WARN, "Land mode: a fixed-wing lands wherever it is"),
        ({"COM_OBL_RC_ACT": 6.0}, FAIL, "Terminate: ends the flight in the air; set "
                                        "COM_OBL_RC_ACT = 5 (Hold"),
        ({"COM_OBL_RC_ACT": 7.0}, FAIL, "Disarm: ends the flight in the air"),
        ({"COM_OBL_RC_ACT": 9.0}, FAIL, "not an offboard-loss action PX4 knows"),
        ({"COM_OBL_RC_ACT": 3.5}, FAIL, "not an offboard-loss action PX4 knows"),
        ({"FW_AIRSPD_MIN": 14.0}, FAIL, "above envelope.airspeed_min_m_s 12 m/s: PX4 holds and "
                                        "hands back no slower than it; set FW_AIRSPD_MIN <= 12"),
        ({"FW_AIRSPD_MAX": 20.0}, FAIL, "below envelope.airspeed_max_m_s 30 m/s: PX4 clips the "
                                        "speeds the NMPC plans; set FW_AIRSPD_MAX >= 30"),
        ({"FW_AIRSPD_STALL": 10.0}, FAIL, "= 12.5 m/s is above envelope.airspeed_min_m_s 12 m/s: "
                                          "the steepest allowed turn at the slowest allowed speed "
                                          "stalls; raise airspeed_min_m_s to >= 12.5"),
        ({"FW_AIRSPD_STALL": 0.0}, FAIL, "must be > 0"),
        ({"FW_AIRSPD_TRIM": 26.0}, WARN, "turns no tighter than 58 m at bank_max 50 deg, wider than "
                                         "the 45 m orbit PX4 is handed back (DO_ORBIT flies at "
                                         "trim): it circles wide of the orbit; trim <= 22.9 m/s"),
        ({"FW_AIRSPD_TRIM": 0.0}, FAIL, "must be > 0"),
        ({"FW_R_LIM": 45.0}, WARN, "below envelope.bank_max_deg 50 deg: the attitude method's "
                                   "setpoints bypass it"),
        ({"FW_P_LIM_MAX": 20.0}, FAIL, "below asin(climb_max 5 / airspeed_min 12) = 24.6 deg"),
        ({"FW_P_LIM_MAX": math.nan}, FAIL, "is not a finite number"),
        ({"FW_R_LIM": None}, FAIL, "FW_R_LIM: no PARAM_VALUE answer"),
    ],
)
def test_each_px4_parameter_red_or_amber(params, change, verdict, reason):
    name = next(iter(change))
    ap_params = {k: v for k, v in {**FIT_PX4, **change}.items() if v is not None}
    c, _ = px4_check(params, ap_params)
    v, text = item(c, name) if change[name] is not None else next(
        (v, t) for v, t in c.items if t.startswith(name + ":"))
    assert v == verdict and reason in text, text
    others = [x for x, t in c.items if not t.startswith(name)]
    assert others == [PASS] * (len(PX4_RULES) - 1), c.items  # only the bad one is flagged
    assert c.verdict == verdict and c.ok == (verdict == WARN)


def test_envelope_climb_faster_than_its_slowest_speed_is_red(params):
    import dataclasses

    env = dataclasses.replace(params.envelope, climb_max_m_s=12.0)
    c, _ = px4_check(dataclasses.replace(params, envelope=env), FIT_PX4)
    v, text = item(c, "FW_P_LIM_MAX")
    assert v == FAIL and "climb_max_m_s 12 m/s is not below airspeed_min_m_s 12 m/s" in text


def test_a_warning_is_fit_to_fly_and_a_failure_is_not(capsys, good_table, zenoh_peer):
    with StandInAutopilot("px4", params={**FIT_PX4, "FW_R_LIM": 45.0}, version=(1, 15, 2)) as ap:
        rc, v, out = preflight(capsys, table=good_table, mavlink=ap.url, connect=zenoh_peer,
                               extra=("--autopilot", "px4"))
    assert rc == 0 and v == {**ALL_PASS, "autopilot": "WARN"}, out
    assert "FIT TO FLY: all 6 checks passed, with warnings (autopilot)" in out
    assert "                  [WARN] FW_R_LIM = 45 deg below envelope.bank_max_deg 50" in out
    assert "                  [PASS] COM_OF_LOSS_T = 1 s longer than two" in out
    with StandInAutopilot("px4", params={**FIT_PX4, "FW_R_LIM": 45.0, "FW_AIRSPD_MAX": 25.0},
                          version=(1, 15, 2)) as ap:
        rc, v, out = preflight(capsys, table=good_table, mavlink=ap.url, connect=zenoh_peer,
                               extra=("--autopilot", "px4", "--json"))
    import json

    doc = json.loads(out)
    assert rc == 1 and doc["fit_to_fly"] is False and doc["warnings"] == []
    ap_check = next(c for c in doc["checks"] if c["name"] == "autopilot")
    assert ap_check["verdict"] == "FAIL"
    assert {i["verdict"] for i in ap_check["items"]} == {"PASS", "WARN", "FAIL"}


def test_emulator_px4_stock_warns_and_a_fit_setup_passes(capsys, good_table, zenoh_peer):
    with emulator("px4") as url:  # stock PX4: COM_OBL_RC_ACT 0 (Position mode)
        rc, v, out = preflight(capsys, table=good_table, mavlink=url, connect=zenoh_peer,
                               extra=("--autopilot", "px4"))
    assert rc == 0 and v == {**ALL_PASS, "autopilot": "WARN"}, out
    assert "[WARN] COM_OBL_RC_ACT = 0 Position mode: a manual mode" in out
    assert "[PASS] FW_AIRSPD_STALL = 7 m/s" in out
    with emulator("px4", COM_OBL_RC_ACT=5.0) as url:  # an INT32 on the wire, as real PX4 sends
        rc, v, out = preflight(capsys, table=good_table, mavlink=url, connect=zenoh_peer,
                               extra=("--autopilot", "px4"))
    assert rc == 0 and v == ALL_PASS, out
    assert "COM_OBL_RC_ACT 5, FW_AIRSPD_MIN 10 m/s, FW_AIRSPD_MAX 30 m/s, FW_AIRSPD_STALL 7 m/s, " \
           "FW_AIRSPD_TRIM 20 m/s, FW_R_LIM 50 deg, FW_P_LIM_MAX 30 deg" in out
    assert "[PASS] FW_AIRSPD_TRIM = 20 m/s its tightest turn at bank_max 50 deg, 34 m, fits" in out
    assert out.count("[PASS] ") == 6 + len(PX4_RULES) and "FIT TO FLY: all 6 checks passed\n" in out
