"""No-fly zone sets from the GCS (``--gcs-no-fly``): the payload validated as a zone file is,
which set is newest, the loop flying it (or refusing it whole), and ZenohLink over a real
Zenoh session."""

from __future__ import annotations

import io
import json
import math
import time

import pytest

from companion import messages as m
from companion.adapters import make_adapter
from companion.clock import ManualClock
from companion.datatypes import VehicleState
from companion.guidance import NoFlyZone
from companion.loop import Companion
from companion.lvfg import Lvfg
from companion.no_fly import MAX_ZONES, NoFlyZones
from companion.no_fly_live import LiveZones, Offer
from companion.zenoh_link import Received, ZenohLink
from companion.zenoh_session import ZenohOptions, open_session
from tests._companion_peer import ORIGIN, free_tcp_port
from tests.test_companion_loop import FakeBus, FakeLink, Orbits, feed, tick
from tests.test_companion_zenoh import wait

BOARD = NoFlyZones("board.toml", ("depot",), (NoFlyZone(-200.0, -200.0, 15.0),))


def zset(seq: int, *zones: tuple[str, float, float, float], stamp: float = 1000.0) -> m.NoFlyMsg:
    return m.NoFlyMsg(seq, stamp, NoFlyZones("gcs", tuple(z[0] for z in zones),
                                             tuple(NoFlyZone(*z[1:]) for z in zones)))


def test_a_zone_set_round_trips() -> None:
    msg = zset(3, ("school", 100.0, 50.0, 25.0), ("crane", -20.5, 7.25, 10.0))
    back = m.decode_no_fly(m.encode_no_fly(msg))
    assert (back.seq, back.stamp_s) == (3, 1000.0)
    assert back.zones.names == ("school", "crane") and back.zones.zones == msg.zones.zones
    empty = m.decode_no_fly(m.encode_no_fly(zset(4)))
    assert empty.zones.zones == ()  # an empty set is valid: it lifts the GCS's zones


def raw(**over):
    doc = {"schema": m.NO_FLY_SCHEMA, "version": 1, "seq": 1, "stamp_s": 1000.0,
           "zones": [{"name": "a", "x_m": 10.0, "y_m": 20.0, "radius_m": 15.0}]}
    doc.update(over)
    return json.dumps(doc)


def zone(**over):
    z = {"name": "a", "x_m": 10.0, "y_m": 20.0, "radius_m": 15.0}
    z.update(over)
    return [z]


@pytest.mark.parametrize("payload, kind, text", [
    ("not json", "json", "JSON"),
    (raw(schema="convoy-relay/convoy-track"), "schema", "no-fly"),
    (raw(version=2), "version", "version"),
    (raw(extra=1), "field", "extra"),
    (raw(seq=-1), "field", "seq"),
    (raw(stamp_s="now"), "field", "stamp_s"),
    (raw(zones={"a": 1}), "field", "zones"),
    (raw(zones=zone() * 2), "zone", "used twice"),
    (raw(zones=[dict(zone()[0], name=f"z{i}") for i in range(MAX_ZONES + 1)]), "zone", "at most"),
    (raw(zones=zone(radius_m=0.0)), "zone", "radius_m"),
    (raw(zones=zone(radius_m=6000.0)), "zone", "radius_m"),
    (raw(zones=zone(x_m=30000.0)), "zone", "km from the map origin"),
    (raw(zones=zone(radius=15.0)), "zone", "unknown key"),
    (raw(zones=zone(y_m=True)), "zone", "number"),
    (raw(zones=zone(lat_deg=52.0, lon_deg=4.4)), "zone", "map-frame"),
    (raw(zones=[[10.0, 20.0, 15.0]]), "zone", "table"),
    (raw(zones=zone(x_m=float("nan"))), "zone", "finite"),  # json.dumps writes NaN
])
def test_bad_zone_sets_are_refused_with_the_reason(payload, kind, text) -> None:
    with pytest.raises(m.PayloadError, match=text) as exc:
        m.decode_no_fly(payload)
    assert exc.value.kind == kind


def test_the_newest_set_wins_and_too_many_zones_are_refused_whole() -> None:
    live = LiveZones(BOARD, slots=3)
    assert live.zones == BOARD
    assert live.offer(zset(1, ("a", 0.0, 0.0, 10.0))) is Offer.APPLIED
    assert live.zones.names == ("depot", "gcs:a") and live.gcs_seq == 1
    assert live.offer(zset(1, ("a", 0.0, 0.0, 10.0))) is Offer.SAME  # republished
    assert live.offer(zset(0, ("old", 5.0, 5.0, 10.0))) is Offer.SAME  # late
    three = zset(2, ("a", 0.0, 0.0, 10.0), ("b", 50.0, 0.0, 10.0), ("c", 99.0, 0.0, 10.0))
    assert live.offer(three) is Offer.TOO_MANY and live.refused == 1
    assert live.offer(three) is Offer.SAME and live.refused == 1  # said once
    assert live.zones.names == ("depot", "gcs:a")  # what was flown stays
    # a restarted publisher counts from 1 again, later: its set wins
    assert live.offer(zset(1, stamp=2000.0)) is Offer.APPLIED
    assert live.zones.zones == BOARD.zones  # the empty set lifted the GCS's zone, not the file's
    with pytest.raises(ValueError, match="slots"):
        LiveZones(BOARD, slots=0)


class Recording(Lvfg):
    name = "nmpc"

    def __init__(self, params, slots: int) -> None:
        super().__init__(params)
        self.zone_slots = slots
        self.seen: list = []

    def step(self, inp):
        self.seen.append(inp.no_fly)
        return super().step(inp)


def rig(params, slots=3, gcs=True):
    clock = ManualClock(100.0)
    link = FakeLink(clock)
    link.vs = VehicleState(stamp_s=100.0, x_m=-45.0, y_m=30.0, z_m=80.0, chi_rad=math.pi / 2,
                           gamma_rad=0.0, airspeed_m_s=20.0, mode="GUIDED", armed=True)
    g = Recording(params, slots)
    bus, log = FakeBus(), io.StringIO()
    comp = Companion(params, uav_id="uav1", orbits=Orbits(), guidance=g, fallback=Lvfg(params),
                     link=link, make_adapter=lambda kind: make_adapter(kind, link, params, ORIGIN),
                     clock=clock, bus=bus, log_file=log, no_fly=BOARD, gcs_no_fly=gcs)
    return comp, g, bus, link, clock


def test_the_loop_flies_a_gcs_set_from_the_next_tick_and_says_so(params) -> None:
    comp, g, bus, link, clock = rig(params)
    pad = params.companion.no_fly_margin_m
    feed(bus, clock)
    tick(comp, clock)
    assert g.seen[-1] == BOARD.grown(pad) and comp.counters.flat()["zones_flown"] == 1
    bus.zones = Received(zset(1, ("school", 10.0, 20.0, 15.0)), clock.now())
    feed(bus, clock)
    tick(comp, clock)
    assert g.seen[-1] == (NoFlyZone(-200.0, -200.0, 15.0 + pad), NoFlyZone(10.0, 20.0, 15.0 + pad))
    flat = comp.counters.flat()
    assert flat["zones_flown"] == 2 and flat["zones_gcs_seq"] == 1 and flat["zones_gcs_bad"] == 0
    said = [t for t in link.texts if "GCS set" in t]
    assert said == ["relay uav1: no-fly zones now GCS set 1: depot: (-200, -200) m, r 15 m; "
                    "gcs:school: (10, 20) m, r 15 m"]
    # inside the GCS's zone: counted and said like a file's
    link.vs = VehicleState(stamp_s=clock.now(), x_m=12.0, y_m=25.0, z_m=80.0, chi_rad=math.pi / 2,
                           gamma_rad=0.0, airspeed_m_s=20.0, mode="GUIDED", armed=True)
    feed(bus, clock)
    tick(comp, clock)
    assert comp.counters.no_fly_inside == 1
    assert "relay uav1: inside no-fly zone gcs:school" in link.texts
    # republished: nothing new is said
    feed(bus, clock)
    tick(comp, clock)
    assert len([t for t in link.texts if "GCS set" in t]) == 1


def test_a_set_beyond_the_nmpc_slots_is_refused_and_the_zones_stay(params) -> None:
    comp, g, bus, link, clock = rig(params, slots=2)
    bus.zones = Received(zset(1, ("a", 10.0, 20.0, 15.0)), clock.now())
    feed(bus, clock)
    tick(comp, clock)
    before = g.seen[-1]
    assert len(before) == 2
    bus.zones = Received(zset(2, ("a", 10.0, 20.0, 15.0), ("b", 90.0, 20.0, 15.0)), clock.now())
    feed(bus, clock)
    tick(comp, clock, 3)
    assert g.seen[-1] == before
    flat = comp.counters.flat()
    assert flat["zones_gcs_bad"] == 1 and flat["zones_gcs_seq"] == 1 and flat["zones_flown"] == 2
    assert [t for t in link.texts if "refused" in t] == [
        "relay uav1: GCS no-fly set 2 refused: 3 zones, 2 slots"]


def test_without_gcs_no_fly_the_bus_is_not_asked(params) -> None:
    comp, g, bus, _link, clock = rig(params, gcs=False)
    bus.zones = Received(zset(1, ("a", 10.0, 20.0, 15.0)), clock.now())
    feed(bus, clock)
    tick(comp, clock)
    assert len(g.seen[-1]) == 1 and comp.live_zones is None


def test_a_new_set_drops_a_kept_loiter_orbit_it_crosses(params) -> None:
    comp, _g, bus, _link, clock = rig(params)
    feed(bus, clock)
    tick(comp, clock)
    kept = comp._loiter_clear
    assert kept is not None  # the orbit (0, 30) cleared the board's zone
    bus.zones = Received(zset(1, ("on it", kept.centre_x_m, kept.centre_y_m, 10.0)), clock.now())
    comp._ingest_zones()
    assert comp._loiter_clear is None


def test_zenoh_link_keeps_the_newest_set_and_counts_bad_ones() -> None:
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    mission = "ztest"
    with open_session(ZenohOptions(mode="peer", listen=(ep,))) as gcs, \
            ZenohLink(ZenohOptions(mode="peer", connect=(ep,)), mission=mission, uav_id="uav1",
                      pair_id=None, now=time.monotonic, gcs_no_fly=True) as zl, \
            ZenohLink(ZenohOptions(mode="peer", connect=(ep,)), mission=mission, uav_id="uav3",
                      pair_id=None, now=time.monotonic) as deaf:
        two = zset(2, ("school", 10.0, 20.0, 15.0))

        def put_until_seen():
            gcs.put(m.key_no_fly(mission), m.encode_no_fly(two))
            time.sleep(0.05)
            return zl.no_fly_set() is not None

        assert wait(put_until_seen)
        gcs.put(m.key_no_fly(mission), m.encode_no_fly(zset(1, ("older", 0.0, 0.0, 5.0))))
        gcs.put(m.key_no_fly(mission), raw(zones=zone(radius_m=-1.0)).encode())
        gcs.put(m.key_no_fly(mission), b"{")
        assert wait(lambda: zl.counters_copy().get("no_fly_json") == 1
                    and zl.counters_copy().get("no_fly_zone") == 1)
        got = zl.no_fly_set().msg  # the older set did not replace it
        assert (got.seq, got.zones.names, got.zones.zones) == (2, two.zones.names, two.zones.zones)
        assert deaf.no_fly_set() is None and deaf.key_no_fly is None  # not subscribed
