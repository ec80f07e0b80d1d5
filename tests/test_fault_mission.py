"""Process faults inside the REAL multi-process SITL mission (sim.mission_faults): one 30 s
run of Case 1 at 3x real time (Zenoh router, JSBSim world, relay-gcs convoy, two
relay-companion run with the NMPC, each its own OS process) in which

- the GCS bridge's track publisher (``relay-gcs convoy``) is SIGKILLed at 4 s and started
  again 6 s later: both companions predict (degraded, track_stale), hold the last orbit past
  track_predict_s, keep commanding every tick, never hand back, and re-engage on the new track;
- the pair companion (uav2) is SIGKILLed at 18 s and started again 1 s later: uav1 flies
  alone (degraded, pair_missing) and picks the pair up again; uav2's new process re-engages
  and its first commands continue from where the aircraft is (bank slew) without a jump.

The same two faults on the PX4 personality (25 s): the GCS restart holds in OFFBOARD; the
dead companion's UAV fails safe to AUTO.RTL and the restarted companion does not fight it.

Asserted on the companions' tick logs (state and what was sent, every tick), the world's
ground truth and the report's ``faults`` section. Plus every rejection of a bad fault.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

import pytest

from sim.mission import FOLLOWERS, MissionConfig, MissionRun, load_run, run_mission
from sim.mission_faults import (
    FaultError,
    KillRestart,
    add_to_report,
    check_schedule,
    fault_summary,
    parse_fault,
)
from sim.mission_procs import MissionError
from tests.deploy_support import route_area_table

DURATION_S = 30.0
SPEEDUP = 3.0
FAULTS = (KillRestart("gcs", 4.0, 6.0), KillRestart("uav2", 18.0, 1.0))
PX4_DURATION_S = 25.0
PX4_FAULTS = (KillRestart("gcs", 4.0, 6.0), KillRestart("uav2", 14.0, 2.0))


# --- rejections (no processes) ---------------------------------------------------------------
@pytest.mark.parametrize(("text", "why"), [
    ("gcs", r"expected TARGET@AT\+DOWN"), ("gcs@20", r"expected TARGET@AT\+DOWN"),
    ("gcs@x+5", r"expected TARGET@AT\+DOWN"), ("gcs@20+y", r"expected TARGET@AT\+DOWN"),
    ("@20+5", "unknown target"), ("radar@20+5", "unknown target"),
    ("uav3@20+5", "unknown target"), ("gcs@-1+5", "before route time 0"),
    ("gcs@20+0", "DOWN must be > 0"), ("gcs@20+-3", "DOWN must be > 0"),
    ("gcs@nan+5", "finite"), ("gcs@inf+5", "finite"), ("uav2@20+inf", "finite"),
])
def test_bad_fault_text_is_refused_with_the_reason(text: str, why: str) -> None:
    with pytest.raises(FaultError, match=why):
        parse_fault(text)


def test_fault_spelling_round_trips() -> None:
    f = parse_fault(" uav2@25.5+3 ")
    assert f == KillRestart("uav2", 25.5, 3.0) and f.child == "companion-uav2"
    assert parse_fault(str(f)) == f and str(parse_fault("gcs@20+5")) == "gcs@20+5"
    with pytest.raises(FaultError, match="finite"):
        KillRestart("gcs", "20", 5.0)  # type: ignore[arg-type]


@pytest.mark.parametrize(("faults", "why"), [
    ((KillRestart("gcs", 25.0, 5.0),), "not before the end"),
    ((KillRestart("uav1", 28.0, 3.0),), "not before the end"),
    ((KillRestart("uav1", 5.0, 3.0), KillRestart("uav1", 12.0, 2.0)), "same target again"),
    (("gcs@1+2",), "not a fault"),
])
def test_bad_schedule_is_refused(faults: tuple[Any, ...], why: str) -> None:
    with pytest.raises(FaultError, match=why):
        check_schedule(faults, 30.0)
    check_schedule((KillRestart("uav1", 5.0, 3.0), KillRestart("uav1", 18.0, 2.0),
                    KillRestart("gcs", 6.0, 3.0)), 30.0)  # separate, overlapping targets: ok


def test_mission_refuses_a_bad_schedule_before_starting_anything(tmp_path: Path) -> None:
    cfg = MissionConfig(case="case1", out_dir=tmp_path / "m", duration_s=10.0,
                        faults=(KillRestart("gcs", 8.0, 5.0),), progress=False)
    with pytest.raises(MissionError, match="not before the end of the 10 s mission"):
        run_mission(cfg)
    assert not (tmp_path / "m" / "logs").exists()


def test_cli_refuses_a_bad_fault(capsys: pytest.CaptureFixture[str]) -> None:
    from sim.commands import mission_cmd

    p = argparse.ArgumentParser(prog="relay-sim mission")
    mission_cmd.add_arguments(p)
    with pytest.raises(SystemExit) as e:
        p.parse_args(["case1", "--fault", "radar@20+5"])
    assert e.value.code == 2
    assert "unknown target 'radar'" in capsys.readouterr().err
    a = p.parse_args(["case1", "--fault", "gcs@20+5", "--fault", "uav1@40+3"])
    assert a.faults == [KillRestart("gcs", 20.0, 5.0), KillRestart("uav1", 40.0, 3.0)]


# --- the real mission -------------------------------------------------------------------------
@pytest.fixture(scope="module")
def table(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small orbit table covering the route's first 45 s (built by the real CLI)."""
    return route_area_table(tmp_path_factory.mktemp("faulttable") / "case1-area.tbl", "case1",
                            DURATION_S)


def _fly(table: Path, out: Path, personality: str, duration_s: float,
         faults: tuple[KillRestart, ...]) -> tuple[MissionRun, dict[str, Any]]:
    from sim.report import write_report

    cfg = MissionConfig(case="case1", guidance="nmpc", personality=personality,
                        table_path=table, out_dir=out, duration_s=duration_s, speedup=SPEEDUP,
                        relay=False, monitor=False, progress=False, faults=faults)
    run = run_mission(cfg)
    return run, add_to_report(run, write_report(run, plots=False))


@pytest.fixture(scope="module")
def flown(table: Path, tmp_path_factory: pytest.TempPathFactory
          ) -> tuple[MissionRun, dict[str, Any]]:
    return _fly(table, tmp_path_factory.mktemp("faultmission") / "run", "ardupilot",
                DURATION_S, FAULTS)


@pytest.fixture(scope="module")
def flown_px4(table: Path, tmp_path_factory: pytest.TempPathFactory
              ) -> tuple[MissionRun, dict[str, Any]]:
    return _fly(table, tmp_path_factory.mktemp("faultpx4") / "run", "px4", PX4_DURATION_S,
                PX4_FAULTS)


def _ticks(run: MissionRun, name: str) -> list[dict[str, Any]]:
    return [json.loads(x) for x in run.logs[name].read_text().splitlines()]


def _sent(r: dict[str, Any], kind: str, key: str) -> float | None:
    return next((float(s[key]) for s in r.get("sent", []) if s["kind"] == kind), None)


def test_every_fault_happened_as_scheduled(flown: tuple[MissionRun, dict[str, Any]]) -> None:
    run, doc = flown
    evs = doc["faults"]["events"]
    assert [e["fault"] for e in evs] == ["gcs@4+6", "uav2@18+1"]
    for e, f in zip(evs, FAULTS, strict=True):
        assert e["result"] == "up" and e["exit_code"] == -9 and e["new_pid"] != e["old_pid"]
        assert f.at_s <= e["kill_s"] <= f.at_s + 0.5  # on simulator time (50 ms polling)
        assert e["restart_s"] - e["kill_s"] >= f.down_s - 1e-6
        assert e["up_s"] >= e["restart_s"]
    procs = {p["name"]: p["pid"] for p in json.loads(
        (run.config.out_dir / "logs" / "processes.json").read_text())}
    assert procs["convoy"] == evs[0]["new_pid"] and procs["companion-uav2"] == evs[1]["new_pid"]
    # two processes in uav2's tick log (ticks count from 1 again), one in uav1's
    assert evs[1]["processes_in_tick_log"] == 2
    assert sum(1 for r in _ticks(run, "uav1") if r["tick"] == 1) == 1
    # the followers stayed under companion control all along (never handed to the autopilot)
    s = run.truth.samples
    for _, sid in FOLLOWERS:
        assert set(s.mode[sid]) == {"GUIDED"}
    # the report's sections and the run folder keep the faults
    saved = json.loads((run.config.out_dir / "metrics.json").read_text())
    assert saved["faults"]["events"][1]["fault"] == "uav2@18+1"
    assert "## Faults" in (run.config.out_dir / "report.md").read_text()
    again = load_run(run.config.out_dir)
    assert again.config.faults == FAULTS
    assert fault_summary(again)["events"] == json.loads(json.dumps(
        doc["faults"]["events"], default=str))


def _check_gcs_restart(run: MissionRun, ev: dict[str, Any]) -> None:
    cp = run.params.companion
    # the track was gone longer than track_predict_s, shorter than track_hold_s
    assert cp.track_predict_s < ev["track_or_status_gap_s"] < cp.track_hold_s
    for name, _ in FOLLOWERS:
        u = ev["uavs"][name]
        down = [r for r in _ticks(run, name) if ev["kill_sim_s"] <= r["t"] < ev["up_sim_s"]]
        assert down and all(r["state"] in ("engaged", "degraded", "holding") for r in down)
        assert any(r["state"] == "degraded" and "track_stale" in r["reasons"] for r in down)
        assert any(r["state"] == "holding" for r in down), u["state_changes"]
        held = [r for r in down if r["state"] == "holding"]
        assert all(r["track_age_s"] > cp.track_predict_s for r in held)
        # never stopped commanding: a command every tick, the held orbit while holding
        assert all("cmd" in r and r.get("sent") for r in down)
        assert u["longest_command_gap_s"] <= 2 * cp.tick_s + 0.05
        assert not u["handed_back"] and u["outside_envelope"] == 0
        # engaged again on the first ticks with the new track
        assert u["engaged_after_up_s"] is not None and u["engaged_after_up_s"] <= 2.0
        after = u["ticks_after"]
        assert after.get("engaged", 0) >= 0.8 * sum(after.values()), after


def test_gcs_restart_holds_then_reengages(flown: tuple[MissionRun, dict[str, Any]]) -> None:
    run, doc = flown
    _check_gcs_restart(run, doc["faults"]["events"][0])


def test_pair_companion_restart(flown: tuple[MissionRun, dict[str, Any]]) -> None:
    run, doc = flown
    ev = doc["faults"]["events"][1]
    cp = run.params.companion
    u1, u2 = ev["uavs"]["uav1"], ev["uavs"]["uav2"]
    # uav1 notices the pair gone and flies alone, commanding every tick, until the restarted
    # pair's first tick (its first plan may reach uav1 before the harness hears its status,
    # which is what up_sim_s marks: CI saw uav1 engaged again one tick before up_sim_s)
    rows1 = _ticks(run, "uav1")
    first2 = min((r["t"] for r in _ticks(run, "uav2") if r["t"] >= ev["restart_sim_s"]),
                 default=ev["up_sim_s"])
    end1 = min(ev["up_sim_s"], first2)
    down1 = [r for r in rows1 if ev["kill_sim_s"] + 2 * cp.tick_s <= r["t"] < end1]
    assert down1 and all(r["state"] == "degraded" and "pair_missing" in r["reasons"]
                         for r in down1), [(r["state"], r["reasons"]) for r in down1]
    assert u1["longest_command_gap_s"] <= 2 * cp.tick_s + 0.05 and u1["outside_envelope"] == 0
    # ... and picks the pair up again once the new uav2 plans
    back = next(r for r in rows1 if r["t"] >= ev["up_sim_s"] and "pair_missing" not in
                r["reasons"])
    assert back["t"] - ev["up_sim_s"] <= 3.0 and back["state"] == "engaged"
    # uav2: nothing from it while dead, engaged within a few ticks of its restart
    rows2 = _ticks(run, "uav2")
    assert not [r for r in rows2 if ev["kill_sim_s"] + 0.1 < r["t"] < ev["restart_sim_s"]]
    assert u2["engaged_after_up_s"] is not None and u2["engaged_after_up_s"] <= 4 * cp.tick_s
    assert u2["outside_envelope"] == 0 and not u2["handed_back"]
    after = u2["ticks_after"]
    assert after.get("engaged", 0) >= 0.8 * sum(after.values()), after
    # the first commands after the restart do not jump
    first = [r for r in rows2 if r["t"] >= ev["restart_sim_s"]
             and _sent(r, "attitude_override", "roll_rad") is not None][:4]
    rolls = [math.degrees(_sent(r, "attitude_override", "roll_rad") or 0.0) for r in first]
    last = [r for r in rows2 if r["t"] < ev["kill_sim_s"]
            and _sent(r, "attitude_override", "roll_rad") is not None][-1]
    roll_last = math.degrees(_sent(last, "attitude_override", "roll_rad") or 0.0)
    assert abs(ev["restart_step"]["roll_step_deg"] - abs(rolls[0] - roll_last)) < 0.02
    rate = getattr(cp, "engage_bank_rate_deg_s", None)
    if rate is None:
        pytest.skip("no engagement bank slew in the adapter (companion.engage_bank_rate_deg_s):"
                    " nothing bounds the first commands; the step is in the report")
    step = rate * cp.tick_s
    # with the engagement slew: the first command within rate x tick_s of the aircraft's
    # true bank (10 Hz truth: + 5 deg), each slew-limited one within that of the one before
    clamped = [any("bank_slew" in x.get("clamped", []) for x in r.get("sent", []))
               for r in first]
    assert all(abs(b - a) <= step + 0.05 for a, b, c in zip(rolls, rolls[1:], clamped[1:])
               if c), (rolls, clamped)
    truth = [json.loads(x) for x in run.logs["truth"].read_text().splitlines()]
    t1 = first[0]["t"]
    rec = min(truth, key=lambda x: abs(x["t"] - t1))
    bank = math.degrees(next(v["roll"] for v in rec["v"] if v["id"] == 2))
    # (ArduPlane flies the dead companion's last roll for GUIDED_TIMEOUT, 3 s, then turns
    # for its own GUIDED loiter point: after ~3.5 s the true bank, not the last command, is
    # what the first new command must continue from)
    gap = t1 - last["t"]
    print(f"FAULT-MISSION uav2 bank: last {roll_last:.1f} deg, true {bank:.1f} deg at the "
          f"first new command {gap:.2f} s later, first commands {[round(x, 1) for x in rolls]}")
    assert abs(rolls[0] - bank) <= step + 5.0, (rolls[0], bank)


def test_out_of_communication_is_reported_per_fault(
        flown: tuple[MissionRun, dict[str, Any]]) -> None:
    run, doc = flown
    sec = doc["faults"]
    per, both = run.truth.out_counts()
    assert sec["out_of_comm_run"] == [*per, both] == doc["metrics"]["out_of_comm"]
    n = len(run.truth.samples.t_s)
    for ev in sec["events"]:
        oc = ev["out_of_comm_window"]
        lo, hi = ev["window_s"]
        expect = sum(1 for t in run.truth.samples.t_s if lo - 0.01 <= t <= hi + 0.01)
        assert abs(oc["samples"] - expect) <= 1 and oc["samples"] <= n
        assert all(0 <= k <= oc["samples"] for k in oc["per_uav"])
        assert 0 <= oc["both"] <= min(oc["per_uav"])
    print("FAULT-MISSION", json.dumps({e["fault"]: e["out_of_comm_window"]
                                       for e in sec["events"]}), "run", sec["out_of_comm_run"])


# --- PX4: the same faults, the autopilot's own failsafe -------------------------------------
def test_px4_gcs_restart_holds_in_offboard(flown_px4: tuple[MissionRun, dict[str, Any]]) -> None:
    """The setpoint stream goes on while the companions hold: PX4 stays in OFFBOARD."""
    run, doc = flown_px4
    ev = doc["faults"]["events"][0]
    assert ev["result"] == "up" and ev["exit_code"] == -9
    _check_gcs_restart(run, ev)
    s = run.truth.samples
    lo, hi = ev["window_s"]
    for _, sid in FOLLOWERS:
        assert {m for t, m in zip(s.t_s, s.mode[sid]) if lo <= t <= hi} == {"OFFBOARD"}


def test_px4_dead_companion_fails_safe_and_the_new_one_does_not_fight(
        flown_px4: tuple[MissionRun, dict[str, Any]]) -> None:
    """PX4 leaves OFFBOARD for AUTO.RTL COM_OF_LOSS_T (1 s) after the dead companion's stream
    stops; the restarted companion then waits (it never had the mode) and sends nothing but
    the priming setpoint PX4 ignores outside OFFBOARD, until the operator gives OFFBOARD
    back (nobody does here); uav1 flies on alone."""
    run, doc = flown_px4
    ev = doc["faults"]["events"][1]
    cp = run.params.companion
    assert ev["result"] == "up" and ev["exit_code"] == -9
    s = run.truth.samples
    kill = ev["kill_s"]
    modes2 = list(zip(s.t_s, s.mode[2], strict=True))
    assert {m for t, m in modes2 if t < kill} == {"OFFBOARD"}
    assert {m for t, m in modes2 if t >= kill + 1.0 + 1.0} == {"AUTO.RTL"}
    assert set(s.mode[1]) == {"OFFBOARD"}
    new = [r for r in _ticks(run, "uav2") if r["t"] >= ev["restart_sim_s"]]
    assert new and all(r["state"] == "waiting" and "AUTO.RTL" in " ".join(r["reasons"])
                       for r in new), {(r["state"], *r["reasons"]) for r in new}
    assert not any("cmd" in r for r in new)
    # the priming setpoint only: the aircraft's own attitude held (PX4 ignores it in RTL)
    assert all(x["kind"] == "attitude_thrust" and x.get("prime") == 1.0
               for r in new for x in r.get("sent", []))
    rows1 = [r for r in _ticks(run, "uav1") if r["t"] >= ev["kill_sim_s"] + 2 * cp.tick_s]
    assert rows1 and all(r["state"] == "degraded" and "pair_missing" in r["reasons"]
                         and "cmd" in r for r in rows1)
    u1 = ev["uavs"]["uav1"]
    assert u1["outside_envelope"] == 0 and not u1["handed_back"]
    assert u1["longest_command_gap_s"] <= 2 * cp.tick_s + 0.05
