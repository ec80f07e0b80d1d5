"""A dead ArduPlane companion leaves its UAV circling the last orbit (not the parking point).

One real multi-process Case 1 mission (Zenoh router, JSBSim world with the emulated ArduPlane,
relay-gcs convoy, two relay-companion run with the NMPC): uav1's companion is SIGKILLed at
24 s and stays dead until 80 s of the 82 s mission (``--fault uav1@24+56``). While it
commanded, it kept ArduPlane's own GUIDED loiter point on its current orbit
(``companion.guided_loiter_period_s``), at a radius ArduPlane can turn at the speed it keeps
(``loiter_radius_m``); after GUIDED_TIMEOUT ArduPlane flies to that point and circles it,
within radio range of the convoy, instead of heading for the point where GUIDED was entered at
the start of the mission (the parking point), as it did before.

Asserted on uav1's tick log (the loiter point it last aimed at), the world's ground truth and
the companion's process log (no refusal of the loiter point).
"""

from __future__ import annotations

import itertools
import json
import math
from typing import Any

import numpy as np
import pytest

from companion.adapters.ardupilot import loiter_radius_m
from companion.adapters.base import Envelope
from sim.mission import MissionConfig, MissionRun, run_mission
from sim.mission_faults import KillRestart
from tests.deploy_support import route_area_table

DURATION_S = 82.0
KILL = KillRestart("uav1", 24.0, 56.0)
# from the kill: GUIDED_TIMEOUT (3 s), the flight over and the L1 capture. The capture is slow
# (L1 distance ~100 m at 25 m/s, over the ~55 m radius): from 576 starts 60-120 m out, any
# heading, the L1 law with a 0.35 s bank lag stays within 9 m of its circle after 12 s
# (median), 30 s (p90), 38 s (worst). 20 s failed once in CI (a circle 13 m off its point).
SETTLE_S = 42.0


@pytest.fixture(scope="module")
def flown(tmp_path_factory: pytest.TempPathFactory) -> MissionRun:
    base = tmp_path_factory.mktemp("loiterfault")
    table = route_area_table(base / "case1-area.tbl", "case1", DURATION_S)
    cfg = MissionConfig(case="case1", guidance="nmpc", personality="ardupilot",
                        table_path=table, out_dir=base / "run", duration_s=DURATION_S,
                        speedup=4.0, relay=False, monitor=False, progress=False,
                        faults=(KILL,))
    return run_mission(cfg)


def _ticks(run: MissionRun, name: str) -> list[dict[str, Any]]:
    return [json.loads(x) for x in run.logs[name].read_text().splitlines()]


def test_dead_companion_leaves_the_uav_circling_the_last_orbit(flown: MissionRun) -> None:
    run = flown
    cp = run.params.companion
    assert cp.guided_loiter_period_s > 0
    # every tick before the restart: the companion lives until the SIGKILL lands, which can
    # be a tick after the kill's mission time (a CI run had one more loiter point sent at
    # exactly t0 + 24 s, and the test checked the circle against the one before, 21 m off)
    restart_sim = run.t0_sim_s + KILL.up_s
    rows = [r for r in _ticks(run, "uav1") if r["t"] < restart_sim]
    # while it commanded, it aimed ArduPlane's loiter point at its orbit: on the first
    # commanding tick, then at least every period (or sooner, as the orbit moved)
    aims = [(r["t"], s) for r in rows for s in r.get("sent", []) if s["kind"] == "guided_loiter"]
    engaged = [r["t"] for r in rows if r["state"] in ("engaged", "degraded")]
    assert engaged and aims and aims[0][0] == engaged[0]
    gaps = [b[0] - a[0] for a, b in itertools.pairwise(aims)]
    assert all(g <= cp.guided_loiter_period_s + cp.tick_s + 1e-6 for g in gaps), gaps
    last = next(r for r in reversed(rows) if "orbit0" in r)
    ox, oy, oh = last["orbit0"]
    # the loiter point last sent, in the map frame (the world's home is the map origin)
    from companion.frames import GeoOrigin

    spec = json.loads((run.config.out_dir / "logs" / "world_spec.json").read_text())
    home = GeoOrigin(*spec["home"])
    a = aims[-1][1]
    cx, cy, _ = (float(v) for v in home.mavlink_to_enu(int(a["lat_e7"]), int(a["lon_e7"]), 0))
    assert math.hypot(cx - ox, cy - oy) <= cp.guided_loiter_move_m + 1.0  # ~the last orbit
    # its radius: r_d - 16 m, but never a tighter turn than the envelope's bank allows at the
    # speed the companion was sending (ArduPlane keeps it in the loiter)
    v_sent = next(x["airspeed_m_s"] for r in reversed(rows) for x in r.get("sent", [])
                  if x["kind"] == "change_speed" and r["t"] <= aims[-1][0])
    assert a["radius_m"] == pytest.approx(
        loiter_radius_m(run.params.orbit.r_d_m, Envelope(run.params.envelope).turn_radius_m(v_sent)),
        abs=0.01)
    # ArduPlane keeps the last GUIDED_CHANGE_ALTITUDE target (guided_state survives; the
    # reposition's altitude is only used without one): the height it was flying at + lead
    z_last = next(x["target_z_m"] for r in reversed(rows) for x in r.get("sent", [])
                  if x["kind"] == "change_altitude")
    # ArduPlane never refused it (the companion logs refusals and missing ACKs)
    plog = (run.config.out_dir / "logs" / "companion-uav1.log").read_text()
    assert "refused the guided loiter point" not in plog
    assert "no COMMAND_ACK for the guided loiter point" not in plog
    # the truth, from GUIDED_TIMEOUT + the flight over until the restart
    from sim.mission import FOLLOWERS

    sid = dict(FOLLOWERS)["uav1"]
    s = run.truth.samples
    truth0 = json.loads(run.logs["truth"].read_text().splitlines()[0])
    park = next((v["x"], v["y"]) for v in truth0["v"] if v["id"] == sid)  # GUIDED entered
    window = [row for t, row in zip(s.t_s, s.uav[sid], strict=True)
              if KILL.at_s + SETTLE_S <= t <= KILL.up_s]
    assert len(window) >= 12
    d_orbit = [math.hypot(row[0] - cx, row[1] - cy) for row in window]
    heights = [row[2] for row in window]
    # the circle flown (algebraic least-squares fit: a partial turn's mean is not its centre)
    w = np.array([row[:2] for row in window])
    sol = np.linalg.lstsq(np.c_[w, np.ones(len(w))], -(w ** 2).sum(axis=1), rcond=None)[0]
    fx, fy = -sol[0] / 2, -sol[1] / 2
    fr = math.sqrt(max(fx * fx + fy * fy - sol[2], 0.0))
    modes = {m for t, m in zip(s.t_s, s.mode[sid], strict=True) if KILL.at_s <= t <= KILL.up_s}
    print(f"LOITER-FAULT uav1: loiter point ({cx:.0f}, {cy:.0f}) m, "
          f"{math.hypot(cx - ox, cy - oy):.1f} m from the last orbit ({ox:.0f}, {oy:.0f}, "
          f"{oh:.0f}) m; parking point ({park[0]:.0f}, {park[1]:.0f}) m, "
          f"{math.hypot(park[0] - cx, park[1] - cy):.0f} m from it; "
          f"{KILL.at_s + SETTLE_S:.0f}-{KILL.up_s:.0f} s (kill at {KILL.at_s:.0f} s): distance to the "
          f"loiter point {min(d_orbit):.1f}-{max(d_orbit):.1f} m, circle flown: centre "
          f"{math.hypot(fx - cx, fy - cy):.1f} m from the loiter point and "
          f"{math.hypot(fx - park[0], fy - park[1]):.0f} m from the parking point, radius "
          f"{fr:.1f} m; height {min(heights):.1f}-{max(heights):.1f} m (last altitude target "
          f"{z_last:.1f} m, last orbit {oh:.0f} m); {len(aims)} loiter points sent; "
          f"modes {sorted(modes)}; loiter radius {a['radius_m']:.1f} m at {v_sent:.1f} m/s")
    assert modes == {"GUIDED"}  # stays in GUIDED (no mode change was ever asked)
    # circling the loiter point, settled, at about the radius sent. (With r_d - 16 = 29 m
    # whatever the speed, the emulated L1 loiter saturated at the bank limit and flew a
    # circle 19-48 m off the point; the 24 s kill catches uav1 crossing the orbit's centre,
    # so the capture swings out to ~100 m before it settles: hence SETTLE_S)
    r_sent = a["radius_m"]
    assert max(d_orbit) < r_sent + 15.0 and min(d_orbit) > r_sent - 5.0, (r_sent, d_orbit)
    assert math.hypot(fx - cx, fy - cy) < 10.0 and r_sent - 5.0 < fr < r_sent + 15.0, (fx, fy, fr)
    assert abs(sum(heights) / len(heights) - z_last) < 5.0
    # and not the parking point (the old behaviour: a WP_LOITER_RAD circle about it)
    assert math.hypot(park[0] - cx, park[1] - cy) > 60.0  # (the geometry tells them apart)
    assert math.hypot(fx - park[0], fy - park[1]) > 45.0
