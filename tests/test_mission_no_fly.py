"""A no-fly zone on the board, end to end: 40 s of Case 1 in SITL (Zenoh router, JSBSim world
with the emulated ArduPlane, relay-gcs convoy, two ``relay-companion run --no-fly``) with the
paper's Fig. 8 zone (``params/no-fly-case1.toml``) across the orbit the UAVs fly.

Asserted on the world's ground truth: the zone is in the way (the orbit circle the companions
were told to fly crosses it), and neither UAV ever enters it; on the companions' logs: each
built its NMPC with one zone slot and never said it was inside. Flown three times: with the
zone file on the board (``--no-fly``); published by the GCS (``relay-gcs no-fly`` as its own
process, companions run with ``--gcs-no-fly``: 8 zone slots, the set applied before the
hand-over); and with the NMPC held to one SQP iteration and its iterates refused
(``--set nmpc.max_iter=1``, ``--nmpc-suboptimal lvfg``), so that LVFG, the approach and
fallback law, flies nearly every tick with the zones.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from companion.no_fly import load_no_fly
from sim.mission import FOLLOWERS, MissionConfig, MissionRun, run_mission
from tests.conftest import ROOT
from tests.deploy_support import route_area_table

DURATION_S = 40.0
ZONES = ROOT / "params" / "no-fly-case1.toml"


@pytest.fixture(scope="module", params=["file", "gcs", "lvfg-fallback"])
def flown(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> MissionRun:
    base = tmp_path_factory.mktemp(f"nofly-{request.param}")
    table = route_area_table(base / "case1-area.tbl", "case1", DURATION_S)
    fallback = request.param == "lvfg-fallback"
    cfg = MissionConfig(case="case1", guidance="nmpc", personality="ardupilot",
                        table_path=table, out_dir=base / "run", duration_s=DURATION_S,
                        speedup=4.0, relay=False, monitor=False, progress=False,
                        no_fly_path=ZONES, no_fly_via="gcs" if request.param == "gcs" else "file",
                        overrides=("nmpc.max_iter=1",) if fallback else (),
                        extra_companion_args=("--nmpc-suboptimal", "lvfg") if fallback else ())
    return run_mission(cfg)


def test_the_uavs_fly_around_a_zone_across_their_orbit(flown: MissionRun) -> None:
    from gcs_bridge.urban import load_default_map
    from sim.report import write_report

    run = flown
    umap = load_default_map()
    (zone,) = load_no_fly(ZONES, umap.origin).zones
    r_d = run.params.orbit.r_d_m
    pad = run.params.companion.no_fly_margin_m
    crossing = 0
    for name, _sid in FOLLOWERS:
        log = (run.config.out_dir / "logs" / f"companion-{name}.log").read_text()
        if run.config.no_fly_via == "file":
            assert "(1 NMPC zone slots): fig8: (275, 155) m, r 20 m" in log
        else:
            assert "(8 NMPC zone slots): none; and the GCS's sets" in log
            assert "no-fly zones now GCS set 1: gcs:fig8: (275, 155) m, r 20 m" in log
        assert "inside no-fly zone" not in log
        ticks = [json.loads(x) for x in run.logs[name].read_text().splitlines()]
        during = [r for r in ticks if r["t"] >= run.t0_sim_s and "orbit0" in r]
        assert len(during) > 60
        if run.config.extra_companion_args:  # LVFG flew (nearly) the whole mission: as the
            # NMPC's fallback, or as the approach law far from the orbit (the same LVFG, the
            # same zones; a UAV 160 m off after a wide turn was in approach for 33 ticks)
            lvfg = sum(r.get("guidance") in ("fallback_lvfg", "approach") for r in during)
            assert lvfg >= 0.8 * len(during), (lvfg, len(during))
        # the orbit circle crosses the zone on some ticks: a UAV flying it would enter
        for r in during:
            d = math.hypot(r["orbit0"][0] - zone.centre_x_m, r["orbit0"][1] - zone.centre_y_m)
            crossing += abs(d - r_d) < zone.radius_m
        assert min(r["nfz_m"] for r in during if "nfz_m" in r) >= 0.0
    assert crossing >= 10, crossing
    # the truth: never inside, at any sample, either UAV
    s = run.truth.samples
    clear = {sid: min(math.hypot(row[0] - zone.centre_x_m, row[1] - zone.centre_y_m)
                      - zone.radius_m for row in s.uav[sid]) for _, sid in FOLLOWERS}
    closest = min(clear.values())
    print(f"NO-FLY SITL: zone {zone}, margin {pad} m, orbit crossing it on {crossing} ticks; "
          f"smallest clearance per UAV {clear}")
    assert closest >= 0.0, clear
    assert closest < pad + 30.0  # (and the UAVs did come near it: the zone mattered)
    # the report says it, from the zone file the mission kept
    doc = write_report(run, plots=False)
    assert doc["metrics"]["no_fly_min_clearance_m"] == pytest.approx(closest, abs=1.0)
    assert "never entered" in (run.config.out_dir / "report.md").read_text()
    assert np.isfinite(doc["metrics"]["orbit_distance_m"])


@pytest.fixture(scope="module")
def zone_in_flight(tmp_path_factory: pytest.TempPathFactory) -> MissionRun:
    """The Fig. 8 zone appears at route time 8 s (the GCS's file was empty until then), with
    the relay UAV flying: the relay point's circle, best without zones, crosses it."""
    base = tmp_path_factory.mktemp("nofly-at")
    table = route_area_table(base / "case1-area.tbl", "case1", DURATION_S)
    empty = base / "empty.toml"
    empty.write_text("")
    cfg = MissionConfig(case="case1", guidance="nmpc", personality="ardupilot",
                        table_path=table, out_dir=base / "run", duration_s=DURATION_S,
                        speedup=4.0, relay=True, monitor=False, progress=False,
                        no_fly_path=empty, no_fly_via="gcs", no_fly_at=((8.0, str(ZONES)),))
    return run_mission(cfg)


def test_a_zone_added_in_flight_is_kept_out_of_and_moves_the_relay(zone_in_flight: MissionRun) -> None:
    from gcs_bridge.relay_follow import circle_clearance
    from gcs_bridge.urban import load_default_map
    from sim.report import write_report

    run = zone_in_flight
    umap = load_default_map()
    zones = load_no_fly(ZONES, umap.origin)
    (zone,) = zones.zones
    logs = run.config.out_dir / "logs"
    assert [t for t, _ in run.zone_schedule] == [0.0, pytest.approx(8.0, abs=0.5)]
    for name, _sid in FOLLOWERS:
        log = (logs / f"companion-{name}.log").read_text()
        assert "no-fly zones now GCS set 1: none" in log
        assert "no-fly zones now GCS set 2: gcs:fig8: (275, 155) m, r 20 m" in log
        assert "inside no-fly zone" not in log
    # the relay point moved off the zone, and the relay UAV was sent to both points
    rp_log = (logs / "relay-point.log").read_text()
    assert "crosses zone gcs:fig8" in rp_log and "moved for GCS set 2" in rp_log
    assert run.relay_moves == 2 and run.relay_point is not None
    rp = run.relay_point
    margin = run.params.companion.no_fly_margin_m
    assert circle_clearance(rp["x_m"], rp["y_m"], rp["radius_m"], zones).clearance_m >= margin
    # the truth: from the moment the zone is in force, neither UAV is inside it, though the
    # orbit crosses it on many ticks
    s = run.truth.samples
    t = np.asarray(s.t_s)
    after = t >= run.zone_schedule[1][0]
    clear = {sid: float(np.min(np.hypot(np.asarray(s.uav[sid])[after, 0] - zone.centre_x_m,
                                        np.asarray(s.uav[sid])[after, 1] - zone.centre_y_m))
                        - zone.radius_m) for _, sid in FOLLOWERS}
    print(f"NO-FLY IN FLIGHT: smallest clearance per UAV after {run.zone_schedule[1][0]:.1f} s "
          f"{clear}; relay point {rp['x_m']:.0f},{rp['y_m']:.0f}")
    assert min(clear.values()) >= 0.0, clear
    doc = write_report(run, plots=False)
    segs = doc["metrics"]["no_fly_segments"]
    assert [g["zones"] for g in segs] == [0, 1] and segs[0]["min_clearance_m"] is None
    assert doc["metrics"]["no_fly_min_clearance_m"] == pytest.approx(min(clear.values()), abs=1.0)
    md = (run.config.out_dir / "report.md").read_text()
    assert "no-fly zones changed in flight" in md and "moved 1 time(s)" in md
