"""LVFG turns away from no-fly zones (companion.lvfg.zone_limited_course): the law the
companion flies on the approach to its orbit and as the NMPC's last fallback."""

from __future__ import annotations

import io
import json
import math

import numpy as np
import pytest

from companion.adapters import make_adapter
from companion.clock import ManualClock
from companion.datatypes import OrbitLookup, VehicleState
from companion.guidance import NoFlyZone
from companion.loop import Companion
from companion.lvfg import Lvfg, zone_limited_course
from companion.no_fly import NoFlyZones
from sim.kinematic import SyntheticOrbitSource, run_closed_loop, straight_route
from sim.scenarios import no_fly_clearance
from tests._companion_peer import ORIGIN
from tests.test_companion_loop import FakeBus, FakeLink, Orbits, feed, tick

ZONE = NoFlyZone(0.0, 0.0, 30.0)
BAND, BUF = 60.0, 5.0


def at(clearance_m: float, bearing_rad: float = math.pi) -> np.ndarray:
    """A point ``clearance_m`` outside ZONE's edge, on ``bearing_rad`` from its centre."""
    r = ZONE.radius_m + clearance_m
    return np.array([r * math.cos(bearing_rad), r * math.sin(bearing_rad)])


def test_far_from_a_zone_or_without_zones_the_course_is_the_fields() -> None:
    east = 0.0  # straight at the centre from the west
    assert zone_limited_course(at(BUF + BAND + 1.0), east, east, (ZONE,), BAND, BUF) == east
    assert zone_limited_course(at(1.0), east, east, (), BAND, BUF) == east
    away = math.pi  # pointing away is never limited, however close
    assert zone_limited_course(at(0.5), away, away, (ZONE,), BAND, BUF) == pytest.approx(away)


def test_the_limit_closes_to_along_the_edge_at_the_buffer_and_straight_out_inside() -> None:
    west = math.pi  # the outward normal at a point west of the centre
    own_left = 0.1  # the UAV heads just left of the centre: it goes round on that side
    chi = zone_limited_course(at(BUF), 0.0, own_left, (ZONE,), BAND, BUF)
    assert math.cos(chi - west) == pytest.approx(0.0, abs=1e-9)  # along the edge
    assert math.sin(chi) > 0.99  # ...northwards (the left side of its course)
    chi = zone_limited_course(at(BUF), 0.0, -own_left, (ZONE,), BAND, BUF)
    assert math.sin(chi) < -0.99  # heading right of the centre: round the other side
    big = NoFlyZone(0.0, 0.0, 100.0)  # deep inside (the band's depth in): straight out
    chi = zone_limited_course(np.array([-(100.0 + BUF - BAND), 0.0]), 0.0, own_left, (big,), BAND, BUF)
    assert math.cos(chi - west) == pytest.approx(1.0)
    # half way into the band: at most 135 deg off the outward normal
    chi = zone_limited_course(at(BUF + BAND / 2), 0.0, own_left, (ZONE,), BAND, BUF)
    assert abs(math.remainder(chi - west, 2 * math.pi)) == pytest.approx(0.75 * math.pi)


def test_the_side_is_the_uavs_own_even_when_the_field_wants_the_other() -> None:
    # field: 30 deg right of the centre; the UAV heads 10 deg left of it. Going round on the
    # field's side would mean turning through the zone.
    chi = zone_limited_course(at(BUF), -math.radians(30), math.radians(10), (ZONE,), BAND, BUF)
    assert math.sin(chi) > 0.99


def test_the_nearest_zone_has_the_last_word() -> None:
    near = NoFlyZone(0.0, 0.0, 30.0)
    far = NoFlyZone(0.0, 200.0, 30.0)
    p = at(BUF)
    chi = zone_limited_course(p, 0.0, 0.1, (near, far), BAND, BUF)
    assert chi == zone_limited_course(p, 0.0, 0.1, (near,), BAND, BUF)


def run_at_zone(params, avoid: bool):
    """One UAV flying to its orbit 380 m east; a 30 m zone where the paper's law is at 9 s."""
    route = straight_route(0.0, 40.0)  # the convoy stands at the origin
    src = SyntheticOrbitSource(80.0, offset_xy_m=(200.0, 0.0))
    zone = NoFlyZone(-5.0, -40.0, 30.0)
    x0 = np.array([-180.0, 0.0, 80.0, 0.0, 0.0, 20.0, 0.0, 0.0])
    res = run_closed_loop([Lvfg(params, avoid_zones=avoid)], route, src, params, x0=[x0],
                          no_fly=(zone,), share_plans=False)
    return res, no_fly_clearance(res, (zone,))


def test_lvfg_goes_round_a_zone_between_it_and_its_orbit(params) -> None:
    res, clear = run_at_zone(params, avoid=True)
    assert clear is not None and clear > 0.0
    rel = res.states[0, -10:, :2] - res.orbit_centre_xy_m[-10:]
    assert np.abs(np.hypot(rel[:, 0], rel[:, 1]) - params.orbit.r_d_m).mean() < 5.0  # got there
    _, paper = run_at_zone(params, avoid=False)
    assert paper is not None and paper < -25.0  # the paper's law flies straight through


class NoOrbits:
    def lookup(self, xy):
        n = len(np.asarray(xy))
        return OrbitLookup(np.full((n, 2), np.nan), np.full(n, np.nan), np.zeros(n), np.zeros(n, bool))


@pytest.mark.parametrize("avoid", [True, False])
def test_the_loiter_turn_without_an_orbit_keeps_out_of_a_zone(params, avoid) -> None:
    # circling left at v0 / r_d (45 m) about the origin; a zone across the circle's north
    x0 = np.array([45.0, 0.0, 80.0, math.pi / 2, 0.0, 20.0, 20.0 / 45.0, 0.0])
    zone = NoFlyZone(0.0, 60.0, 30.0)
    res = run_closed_loop([Lvfg(params, avoid_zones=avoid)], straight_route(0.0, 60.0), NoOrbits(),
                          params, x0=[x0], no_fly=(zone,), share_plans=False)
    assert set(res.status[0]) == {"no_orbit"}
    clear = no_fly_clearance(res, (zone,))
    assert clear is not None
    assert (clear > 0.0) if avoid else (clear < -10.0)


class KeptFallback(Lvfg):
    def __init__(self, params, **kw) -> None:
        super().__init__(params, **kw)
        self.seen: list = []

    def step(self, inp):
        out = super().step(inp)
        self.seen.append((inp.no_fly, out))
        return out


@pytest.mark.parametrize("avoid", [True, False])
def test_the_loops_approach_turns_away_from_a_zone_in_its_way(params, avoid) -> None:
    clock = ManualClock(100.0)
    link = FakeLink(clock)
    # far west of the orbit (centre (0, 30)), heading east at it; a zone on the way, its
    # grown edge 60 m ahead
    link.vs = VehicleState(stamp_s=100.0, x_m=-430.0, y_m=30.0, z_m=80.0, chi_rad=0.0,
                           gamma_rad=0.0, airspeed_m_s=20.0, mode="GUIDED", armed=True)
    zones = NoFlyZones("z.toml", ("on the way",), (NoFlyZone(-330.0, 30.0, 20.0),))
    fb = KeptFallback(params, avoid_zones=avoid)
    log = io.StringIO()
    comp = Companion(params, uav_id="uav1", orbits=Orbits(), guidance=Lvfg(params), fallback=fb,
                     link=link, make_adapter=lambda kind: make_adapter(kind, link, params, ORIGIN),
                     clock=clock, bus=FakeBus(), log_file=log, no_fly=zones)
    feed(comp.bus, clock)
    tick(comp, clock)
    assert json.loads(log.getvalue().splitlines()[-1])["guidance"] == "approach"
    given, out = fb.seen[-1]
    assert given == zones.grown(params.companion.no_fly_margin_m)  # as the NMPC gets them
    if avoid:
        assert abs(out.command.turn_rate_rad_s) > 0.3  # turning away, hard
        assert no_fly_clearance_of(out.plan.positions(), given[0]) > 0.0
    else:  # only the field's own curve onto the orbit
        assert abs(out.command.turn_rate_rad_s) < 0.3


def no_fly_clearance_of(xyz: np.ndarray, zone: NoFlyZone) -> float:
    return float(np.min(np.hypot(xyz[:, 0] - zone.centre_x_m, xyz[:, 1] - zone.centre_y_m)) - zone.radius_m)
