"""No-fly zone files (companion.no_fly): every rejection path fed, both centre forms placed
in the map frame, and the companion loop handing the zones to its guidance and saying when
the UAV is inside one."""

from __future__ import annotations

import io
import json
import math
from dataclasses import replace

import numpy as np
import pytest

from companion.adapters import make_adapter
from companion.adapters.ardupilot import loiter_radius_m
from companion.adapters.base import hold_target
from companion.clock import ManualClock
from companion.datatypes import Orbit, VehicleState
from companion.frames import GeoOrigin
from companion.guidance import NoFlyZone
from companion.loop import Companion
from companion.lvfg import Lvfg
from companion.no_fly import MAX_ZONES, NoFlyError, NoFlyZones, clearance_m, load_no_fly
from companion.supervisor import State
from sim.scenarios import scenario
from tests._companion_peer import ORIGIN
from tests.conftest import ROOT
from tests.test_companion_loop import FakeBus, FakeLink, Orbits, feed, mav, tick

ZONE = 'x_m = 10.0\ny_m = 20.0\nradius_m = 15.0\n'


def write(tmp_path, text: str, name: str = "z.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_local_and_geodetic_centres_land_in_the_map_frame(tmp_path):
    lat, lon, _ = ORIGIN.to_geodetic(np.array([120.0, -80.0, 0.0]))
    z = load_no_fly(write(tmp_path, f'[[zone]]\nname = "a"\n{ZONE}\n'
                          f'[[zone]]\nlat_deg = {float(lat):.9f}\nlon_deg = {float(lon):.9f}\n'
                          'radius_m = 30\n'), ORIGIN)
    assert z.names == ("a", "zone 2")
    assert z.zones[0] == NoFlyZone(10.0, 20.0, 15.0)
    assert z.zones[1].centre_x_m == pytest.approx(120.0, abs=0.01)
    assert z.zones[1].centre_y_m == pytest.approx(-80.0, abs=0.01)
    assert z.zones[1].radius_m == 30.0  # (an integer is a number too)
    assert "a: (10, 20) m, r 15 m" in z.describe()
    assert z.grown(5.0) == (NoFlyZone(10.0, 20.0, 20.0), replace(z.zones[1], radius_m=35.0))


def test_an_empty_file_is_no_zones(tmp_path):
    z = load_no_fly(write(tmp_path, "# nothing here\n"), ORIGIN)
    assert z.zones == () and z.describe() == "none"


def test_the_shipped_example_is_the_kinematic_fig8_zone():
    """params/no-fly-case1.toml is the zone of the case1-nfz scenario (they must not drift)."""
    z = load_no_fly(ROOT / "params" / "no-fly-case1.toml", ORIGIN)
    assert z.zones == scenario("case1-nfz").no_fly and z.names == ("fig8",)


@pytest.mark.parametrize(("text", "msg"), [
    ("[[zone]\n", "not valid TOML"),
    ("zones = 1\n", "unknown top-level key(s) zones"),
    ("zone = 3\n", "array of tables"),
    ("zone = [1]\n", "each zone is a table"),
    ("".join(f"[[zone]]\nx_m = {i}\ny_m = 0\nradius_m = 1\n" for i in range(MAX_ZONES + 1)),
     f"at most {MAX_ZONES}"),
    (f"[[zone]]\n{ZONE}radius = 3\n", "unknown key(s) radius"),
    (f"[[zone]]\n{ZONE}lat_deg = 1.0\nlon_deg = 2.0\n", "not both"),
    ("[[zone]]\nradius_m = 5\n", "has neither"),
    ("[[zone]]\nlat_deg = 51.9\nradius_m = 5\n", "has lat_deg"),
    ("[[zone]]\nx_m = 1\nradius_m = 5\n", "has x_m"),
    ("[[zone]]\nx_m = 1\ny_m = 2\n", "radius_m is missing"),
    ('[[zone]]\nx_m = "1"\ny_m = 2\nradius_m = 5\n', "x_m must be a number"),
    ("[[zone]]\nx_m = true\ny_m = 2\nradius_m = 5\n", "x_m must be a number"),
    ("[[zone]]\nx_m = nan\ny_m = 2\nradius_m = 5\n", "x_m must be finite"),
    ("[[zone]]\nx_m = 1\ny_m = inf\nradius_m = 5\n", "y_m must be finite"),
    ("[[zone]]\nx_m = 1\ny_m = 2\nradius_m = 0\n", "radius_m must be in (0, 5000]"),
    ("[[zone]]\nx_m = 1\ny_m = 2\nradius_m = -4\n", "radius_m must be in"),
    ("[[zone]]\nx_m = 1\ny_m = 2\nradius_m = 6000\n", "radius_m must be in"),
    ("[[zone]]\nlat_deg = 95\nlon_deg = 4\nradius_m = 5\n", "out of range"),
    ("[[zone]]\nlat_deg = 51\nlon_deg = 190\nradius_m = 5\n", "out of range"),
    ("[[zone]]\nlat_deg = 47.37\nlon_deg = 8.54\nradius_m = 5\n", "km from the map origin"),
    ("[[zone]]\nx_m = 25000\ny_m = 0\nradius_m = 5\n", "the wrong frame"),
    (f'[[zone]]\nname = ""\n{ZONE}', "name must be"),
    (f'[[zone]]\nname = 3\n{ZONE}', "name must be"),
    (f'[[zone]]\nname = "{"n" * 65}"\n{ZONE}', "name must be"),
    (f'[[zone]]\nname = "a"\n{ZONE}[[zone]]\nname = "a"\n{ZONE}', "'a' is used twice"),
])
def test_bad_zone_files_are_refused_with_the_reason(tmp_path, text, msg):
    p = write(tmp_path, text)
    with pytest.raises(NoFlyError) as exc:
        load_no_fly(p, ORIGIN)
    assert msg in str(exc.value) and str(p) in str(exc.value)


def test_the_zone_is_named_in_the_error(tmp_path):
    p = write(tmp_path, f'[[zone]]\n{ZONE}\n[[zone]]\nname = "school"\nx_m = 1\ny_m = 2\n')
    with pytest.raises(NoFlyError, match=r"zone 2 \('school'\): radius_m is missing"):
        load_no_fly(p, ORIGIN)


def test_unreadable_or_binary_files_are_refused(tmp_path):
    with pytest.raises(NoFlyError, match="cannot read"):
        load_no_fly(tmp_path / "missing.toml", ORIGIN)
    with pytest.raises(NoFlyError, match="cannot read"):
        load_no_fly(tmp_path, ORIGIN)  # a folder
    p = tmp_path / "b.toml"
    p.write_bytes(b"\xff\xfe\x00zone")
    with pytest.raises(NoFlyError, match="not a UTF-8 text file"):
        load_no_fly(p, ORIGIN)


def test_zone_at_names_the_zone_as_given():
    z = NoFlyZones("f", ("a", "b"), (NoFlyZone(0.0, 0.0, 10.0), NoFlyZone(30.0, 0.0, 10.0)))
    assert [z.zone_at(x, 0.0) for x in (0.0, 9.9, 10.1, 25.0, 45.0)] == ["a", "a", None, "b", None]
    assert NoFlyZones("", (), ()).zone_at(0.0, 0.0) is None


def test_clearance():
    zones = (NoFlyZone(0.0, 0.0, 10.0), NoFlyZone(100.0, 0.0, 5.0))
    assert clearance_m(0.0, 30.0, zones) == pytest.approx(20.0)
    assert clearance_m(98.0, 0.0, zones) == pytest.approx(-3.0)
    assert clearance_m(0.0, 0.0, ()) is None


class Recording(Lvfg):
    """LVFG (fast) standing in for the NMPC, keeping what it was given."""

    name = "nmpc"

    def __init__(self, params) -> None:
        super().__init__(params)
        self.seen: list = []

    def step(self, inp):
        self.seen.append(inp.no_fly)
        return super().step(inp)


def test_the_loop_hands_the_zones_to_its_guidance_and_says_entry_and_exit(params, tmp_path):
    zones = load_no_fly(write(tmp_path, f'[[zone]]\nname = "fig8"\n{ZONE}'), ORIGIN)
    clock = ManualClock(100.0)
    link = FakeLink(clock)
    # outside the zone (15 m around (10, 20)), close enough to the orbit for the NMPC
    link.vs = VehicleState(stamp_s=100.0, x_m=-45.0, y_m=30.0, z_m=80.0, chi_rad=math.pi / 2,
                           gamma_rad=0.0, airspeed_m_s=20.0, mode="GUIDED", armed=True)
    bus, log = FakeBus(), io.StringIO()
    g = Recording(params)
    comp = Companion(params, uav_id="uav1", orbits=Orbits(), guidance=g, fallback=Lvfg(params),
                     link=link, make_adapter=lambda kind: make_adapter(kind, link, params, ORIGIN),
                     clock=clock, bus=bus, log_file=log, no_fly=zones)
    feed(bus, clock)
    tick(comp, clock)
    # every solve gets them, grown by the margin for the autopilot's tracking error
    pad = params.companion.no_fly_margin_m
    assert pad > 0 and g.seen and g.seen[-1] == (NoFlyZone(10.0, 20.0, 15.0 + pad),)
    rec = json.loads(log.getvalue().splitlines()[-1])
    assert rec["nfz_m"] == pytest.approx(math.hypot(-55.0, 10.0) - 15.0, abs=0.01)
    assert comp.counters.no_fly_inside == 0 and not any("no-fly" in t for t in link.texts)
    link.vs = replace(link.vs, x_m=12.0, y_m=25.0)  # inside
    feed(bus, clock)
    tick(comp, clock, 2)
    assert comp.counters.no_fly_inside == 2 and comp.counters.flat()["no_fly_inside"] == 2
    assert [t for t in link.texts if "no-fly" in t] == ["relay uav1: inside no-fly zone fig8"]
    assert json.loads(log.getvalue().splitlines()[-1])["nfz_m"] < 0
    link.vs = replace(link.vs, x_m=-45.0, y_m=30.0)
    feed(bus, clock)
    tick(comp, clock)
    assert [t for t in link.texts if "no-fly" in t][-1] == "relay uav1: out of no-fly zone fig8"
    assert comp.counters.no_fly_inside == 2


def test_origin_far_from_a_geodetic_zone_is_refused(tmp_path):
    """A zone file written for another map (its lat/lon 600+ km away) is not flown."""
    p = write(tmp_path, "[[zone]]\nlat_deg = 47.3769\nlon_deg = 8.5417\nradius_m = 50\n")
    load_no_fly(p, GeoOrigin(47.37, 8.54))  # fine for Zurich
    with pytest.raises(NoFlyError, match="km from the map origin"):
        load_no_fly(p, ORIGIN)


def test_without_an_origin_only_map_frame_centres_are_placed(tmp_path):
    assert load_no_fly(write(tmp_path, f"[[zone]]\n{ZONE}"), None).zones == (
        NoFlyZone(10.0, 20.0, 15.0),)
    p = write(tmp_path, "[[zone]]\nlat_deg = 51.91\nlon_deg = 4.45\nradius_m = 5\n")
    with pytest.raises(NoFlyError, match="needs the map's WGS84 origin"):
        load_no_fly(p, None)


def test_autopilot_loiters_are_kept_clear_of_the_zones(params, tmp_path):
    """ArduPlane's kept GUIDED loiter point and the hand-back loiter are circled by the
    autopilot alone (no NMPC keeps them out of a zone): an orbit whose circle crosses a zone
    grown by the margin is never handed over; the last clear one is, or none at all."""
    pad = params.companion.no_fly_margin_m
    # the test orbits sit 30 m north of the convoy: with the convoy at x = 0 the circle
    # (r_d = 45 m) about (0, 30) crosses this zone; at x = 300 it clears it
    zones = NoFlyZones("z.toml", ("crane",), (NoFlyZone(30.0, 30.0, 10.0),))
    assert clearance_m(0.0, 30.0, zones.grown(pad)) < params.orbit.r_d_m
    assert clearance_m(300.0, 30.0, zones.grown(pad)) >= params.orbit.r_d_m
    clock = ManualClock(100.0)
    link = FakeLink(clock)
    link.vs = VehicleState(stamp_s=100.0, x_m=-60.0, y_m=-60.0, z_m=80.0, chi_rad=0.0,
                           gamma_rad=0.0, airspeed_m_s=20.0, mode="GUIDED", armed=True)
    bus, log = FakeBus(), io.StringIO()
    comp = Companion(params, uav_id="uav1", orbits=Orbits(), guidance=Recording(params),
                     fallback=Lvfg(params), link=link,
                     make_adapter=lambda kind: make_adapter(kind, link, params, ORIGIN),
                     clock=clock, bus=bus, log_file=log, no_fly=zones)

    def latlon(x: float) -> tuple[int, int]:
        return hold_target(ORIGIN, Orbit(x, 30.0, 80.0, params.orbit.r_d_m))[:2]

    def repositions() -> list[tuple[int, int]]:
        return [(c[7], c[8]) for c in link.of("command_int", mav.MAV_CMD_DO_REPOSITION)]

    for _ in range(4):  # no clear orbit seen yet: ArduPlane keeps the point it has
        feed(bus, clock, x=0.0)
        tick(comp, clock)
    assert link.of("attitude") and repositions() == []
    held = comp.counters.loiter_zone_held
    assert held >= 4 and comp.counters.flat()["loiter_zone_held"] == held
    feed(bus, clock, x=300.0)  # a clear orbit: handed over at once
    tick(comp, clock)
    assert repositions() == [latlon(300.0)]
    link.calls.clear()
    for _ in range(14):  # back over the zone for 7 s: the period re-sends the clear one only
        feed(bus, clock, x=0.0)
        tick(comp, clock)
    assert repositions() and set(repositions()) == {latlon(300.0)}
    assert comp.counters.loiter_zone_held > held
    # the track goes stale over the zone: the hand-back loiter is the clear orbit, too
    seen = []
    link.calls.clear()
    while clock.now() < 400.0 and State.HANDED_BACK not in seen:
        seen.append(tick(comp, clock).state)
    assert State.HANDED_BACK in seen
    assert repositions() and repositions()[-1] == latlon(300.0)


def test_the_loiter_check_uses_the_wider_circle_arduplane_would_fly(params):
    """At speed ArduPlane is handed a loiter wider than r_d (it keeps the speed it was last
    sent and cannot turn tighter): a zone clear of the 45 m circle but not of that one holds
    the point."""
    pad = params.companion.no_fly_margin_m
    clock = ManualClock(100.0)
    link = FakeLink(clock)
    link.vs = VehicleState(stamp_s=100.0, x_m=-60.0, y_m=-60.0, z_m=80.0, chi_rad=0.0,
                           gamma_rad=0.0, airspeed_m_s=20.0, mode="GUIDED", armed=True)
    fast = params.uav.v0_m_s + params.uav.v_max_m_s
    ad = make_adapter("ardupilot", link, params, ORIGIN)
    wide = loiter_radius_m(params.orbit.r_d_m, ad.envelope.turn_radius_m(fast))
    assert wide > params.orbit.r_d_m + 10.0
    # the orbit about (0, 30) clears this zone by r_d + 5 m, not by the fast circle
    zone = NoFlyZone(params.orbit.r_d_m + 5.0 + pad + 10.0, 30.0, 10.0)
    comp = Companion(params, uav_id="uav1", orbits=Orbits(), guidance=Recording(params),
                     fallback=Lvfg(params), link=link, make_adapter=lambda kind: ad,
                     clock=clock, bus=FakeBus(), log_file=io.StringIO(),
                     no_fly=NoFlyZones("z.toml", ("mast",), (zone,)))
    feed(comp.bus, clock, x=0.0)
    tick(comp, clock)
    assert comp.counters.loiter_zone_held == 0  # at v0: 41 m, clear
    assert link.of("command_int", mav.MAV_CMD_DO_REPOSITION)
    ad._kept_airspeed_m_s = fast  # as after a tick that sent v0 + v_max
    assert ad.circle_radius_m(Orbit(0.0, 30.0, 80.0, params.orbit.r_d_m)) == pytest.approx(wide)
    feed(comp.bus, clock, x=0.0)
    tick(comp, clock)
    assert comp.counters.loiter_zone_held == 1
