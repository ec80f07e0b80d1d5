"""The relay loiter point follows the GCS's zone sets (``relay-gcs relay-point --publish
--gcs-no-fly``): the decision (gcs_bridge.relay_follow), the publish loop with a stand-in
search (gcs_bridge.relay_publish), the payload's new fields, the monitor's flags, the
simulator's reading of ``--out``; and the two commands as separate OS processes over real
Zenoh on the default map, where the paper's Fig. 8 zone lands on the relay's circle."""

from __future__ import annotations

import json
import math
import os
import subprocess
import threading
import time
from pathlib import Path

import pytest

from companion import messages as m
from companion.clock import ManualClock
from companion.guidance import NoFlyZone
from companion.no_fly import NoFlyZones
from companion.params import load_default_params
from companion.zenoh_session import ZenohOptions, open_session
from gcs_bridge.monitor.state import MonitorState
from gcs_bridge.relay_follow import RelayZoneWatch, circle_clearance
from gcs_bridge.relay_point import (
    RelayPoint,
    RelayPointError,
    decode_relay_point,
    encode_relay_point,
    key_relay_point,
)
from gcs_bridge.relay_publish import Found, RelayPublisher
from sim.mission import RelayPointFile
from tests.test_convoy_publisher import RELAY_GCS, _env, free_port

NONE = NoFlyZones("", (), ())
RP = RelayPoint(250.0, 125.0, 43.0, 45.0, 0.86, (20.0, 30.0, 10.0), "case1")


def zones(*zs: tuple[str, float, float, float]) -> NoFlyZones:
    return NoFlyZones("z", tuple(z[0] for z in zs), tuple(NoFlyZone(*z[1:]) for z in zs))


def zset(seq: int, stamp: float, *zs: tuple[str, float, float, float]) -> m.NoFlyMsg:
    return m.NoFlyMsg(seq, stamp, zones(*zs))


def test_circle_clearance_is_the_gap_to_the_nearest_zone_edge() -> None:
    z = zones(("far", 400.0, 0.0, 10.0), ("near", 100.0, 0.0, 20.0))
    c = circle_clearance(0.0, 0.0, 45.0, z)
    assert c.zone == "near" and c.clearance_m == pytest.approx(35.0)
    assert c.clears(20.0) and not c.clears(40.0)
    inside = circle_clearance(90.0, 0.0, 45.0, z)  # the zone sits on the circle
    assert inside.zone == "near" and inside.clearance_m == pytest.approx(-55.0)
    empty = circle_clearance(0.0, 0.0, 45.0, NONE)
    assert empty.zone == "" and math.isinf(empty.clearance_m) and empty.clears(1e9)


def test_the_watch_applies_newer_sets_only_and_keeps_the_board_s_zones() -> None:
    board = zones(("depot", 0.0, 0.0, 10.0))
    w = RelayZoneWatch(board, margin_m=20.0)
    chk = w.offer(zset(1, 100.0, ("crane", 275.0, 155.0, 20.0)), RP.x_m, RP.y_m, RP.radius_m)
    assert chk is not None and chk.seq == 1 and not chk.clear
    assert chk.clearance.zone == "gcs:crane" and chk.clearance.clearance_m < 0
    assert w.zones.names == ("depot", "gcs:crane")
    assert w.offer(zset(1, 100.0, ("crane", 275.0, 155.0, 20.0)), 250, 125, 45) is None  # repeat
    assert w.offer(zset(9, 50.0), 250, 125, 45) is None  # older stamp: late, ignored
    lifted = w.offer(zset(2, 101.0), RP.x_m, RP.y_m, RP.radius_m)  # an empty set lifts the GCS's
    assert lifted is not None and lifted.clear and w.zones.names == ("depot",)
    # within the margin but not crossing: still not clear
    near = w.offer(zset(3, 102.0, ("mast", 250.0 + 45.0 + 5.0 + 10.0, 125.0, 5.0)), 250, 125, 45)
    assert near is not None and not near.clear and near.clearance.clearance_m == pytest.approx(10.0)


class FakeSession:
    def __init__(self) -> None:
        self.puts: list[RelayPoint] = []

    def put(self, key: str, payload: bytes) -> None:
        self.puts.append(decode_relay_point(payload))

    def declare_queryable(self, key, cb):
        return _Undeclare()

    def declare_subscriber(self, key, cb):
        assert key == m.key_no_fly("t")
        return _Undeclare()


class _Undeclare:
    def undeclare(self) -> None:
        pass


class FakeSearch:
    """The search's interface; answers from a list, and records the zones it was asked."""

    def __init__(self, answers: list[RelayPoint | Exception], gate: threading.Event | None = None) -> None:
        self.params = load_default_params()
        self.answers = answers
        self.asked: list[tuple[NoFlyZone, ...]] = []
        self.gate = gate

    def locate(self, zs: tuple[NoFlyZone, ...]) -> Found:
        self.asked.append(zs)
        if self.gate is not None:
            assert self.gate.wait(30.0)
        a = self.answers.pop(0)
        if isinstance(a, Exception):
            raise a
        return Found(a, None)


def _settle(pub: RelayPublisher) -> None:
    """Step until the worker's search has finished and been taken."""
    for _ in range(200):
        pub.step()
        if pub._job is None:
            return
        time.sleep(0.01)
    raise AssertionError("the search did not finish")


def test_a_zone_on_the_circle_moves_the_point_and_rewrites_out(tmp_path: Path, capsys) -> None:
    moved = RelayPoint(250.0, 50.0, 43.0, 45.0, 0.82, (20.0, 30.0, 10.0), "case1")
    gate = threading.Event()
    search = FakeSearch([moved], gate)
    out = tmp_path / "rp.json"
    pub = RelayPublisher("k", "t", Found(RP, None), search, NONE, out, follow_gcs=True)  # type: ignore[arg-type]
    pub.on_zone_set(b"not json")  # refused, counted, nothing changes
    pub.on_zone_set(m.encode_no_fly(zset(1, 100.0, ("crane", 275.0, 155.0, 20.0))))
    pub.step()
    assert pub.bad_sets == 1
    assert pub.point.zone_conflict == "gcs:crane" and pub.point.zones_seq == 1
    assert decode_relay_point(pub.payload()).zone_conflict == "gcs:crane"  # flagged meanwhile
    gate.set()
    _settle(pub)
    assert search.asked == [(NoFlyZone(275.0, 155.0, 20.0),)]
    assert (pub.point.x_m, pub.point.y_m) == (250.0, 50.0) and pub.moves == 1
    assert pub.point.zone_conflict == "" and pub.point.zones_seq == 1
    assert json.loads(out.read_text())["relay_point"]["y_m"] == 50.0
    # a set that keeps clear of the new circle: it stays, no new search
    pub.on_zone_set(m.encode_no_fly(zset(2, 101.0, ("crane", 275.0, 155.0, 20.0),
                                         ("school", 600.0, 400.0, 20.0))))
    pub.step()
    assert pub._job is None and pub.point.y_m == 50.0 and pub.point.zones_seq == 2
    text = capsys.readouterr()
    assert "GCS zone set refused" in text.err
    assert "crosses zone gcs:crane" in text.out and "moved for GCS set 1" in text.out
    assert "the relay point stays" in text.out


def test_no_clear_circle_keeps_the_point_flagged(capsys) -> None:
    search = FakeSearch([RelayPointError("every loiter circle with LOS to the GCS crosses a no-fly zone")])
    pub = RelayPublisher("k", "t", Found(RP, None), search, NONE, None, follow_gcs=True)  # type: ignore[arg-type]
    pub.on_zone_set(m.encode_no_fly(zset(1, 100.0, ("city", 20.0, 30.0, 2000.0))))
    pub.step()
    _settle(pub)
    assert (pub.point.x_m, pub.point.y_m) == (250.0, 125.0) and pub.moves == 0
    assert decode_relay_point(pub.payload()).zone_conflict == "gcs:city"
    assert "no loiter circle clears the zones of GCS set 1" in capsys.readouterr().out


def test_a_failing_search_keeps_the_point_flagged_and_a_newer_set_is_searched_for(capsys) -> None:
    gate = threading.Event()
    moved = RelayPoint(600.0, 300.0, 43.0, 45.0, 0.7, (20.0, 30.0, 10.0))
    search = FakeSearch([RuntimeError("numba fell over"), moved], gate)
    pub = RelayPublisher("k", "t", Found(RP, None), search, NONE, None, follow_gcs=True)  # type: ignore[arg-type]
    pub.on_zone_set(m.encode_no_fly(zset(1, 100.0, ("crane", 275.0, 155.0, 20.0))))
    pub.step()
    pub.on_zone_set(m.encode_no_fly(zset(2, 101.0, ("crane", 275.0, 155.0, 20.0),
                                         ("mast", 230.0, 100.0, 10.0))))
    pub.step()  # set 2 arrives while set 1's search runs
    gate.set()
    _settle(pub)  # set 1's search failed: set 2's zones are searched for at once
    assert len(search.asked) == 2 and len(search.asked[1]) == 2
    assert (pub.point.x_m, pub.point.zones_seq, pub.point.zone_conflict) == (600.0, 2, "")
    search = FakeSearch([RuntimeError("numba fell over")])
    pub = RelayPublisher("k", "t", Found(RP, None), search, NONE, None, follow_gcs=True)  # type: ignore[arg-type]
    pub.on_zone_set(m.encode_no_fly(zset(1, 100.0, ("crane", 275.0, 155.0, 20.0))))
    pub.step()
    _settle(pub)  # no crash: the point stays, flagged, and the command says why
    assert pub.point.x_m == 250.0 and pub.point.zone_conflict == "gcs:crane"
    assert "search failed: RuntimeError('numba fell over')" in capsys.readouterr().out


def test_a_zone_lifted_during_the_search_keeps_the_point(capsys) -> None:
    gate = threading.Event()
    search = FakeSearch([RelayPoint(250.0, 50.0, 43.0, 45.0, 0.82, (20.0, 30.0, 10.0))], gate)
    pub = RelayPublisher("k", "t", Found(RP, None), search, NONE, None, follow_gcs=True)  # type: ignore[arg-type]
    pub.on_zone_set(m.encode_no_fly(zset(1, 100.0, ("crane", 275.0, 155.0, 20.0))))
    pub.step()
    pub.on_zone_set(m.encode_no_fly(zset(2, 101.0)))  # lifted while searching
    pub.step()
    gate.set()
    _settle(pub)
    assert pub.point.y_m == 125.0 and pub.point.zone_conflict == "" and pub.moves == 0
    assert "cleared the loiter circle during the search" in capsys.readouterr().out


def test_the_loop_publishes_every_period_and_follows_only_when_asked() -> None:
    s = FakeSession()
    pub = RelayPublisher("k", "t", Found(RP, None), FakeSearch([]), NONE, None, follow_gcs=True)  # type: ignore[arg-type]
    pub.run(s, period_s=0.001, count=3)
    assert len(s.puts) == 3 and s.puts[0] == RP

    class NoSubscriptions(FakeSession):
        def declare_subscriber(self, key, cb):
            raise AssertionError("subscribed without --gcs-no-fly")

    pub = RelayPublisher("k", "t", Found(RP, None), FakeSearch([]), NONE, None, follow_gcs=False)  # type: ignore[arg-type]
    pub.run(NoSubscriptions(), period_s=0.001, count=1)


def test_the_payload_s_zone_fields_roundtrip_and_are_validated() -> None:
    rp = RelayPoint(1.0, 2.0, 60.0, 45.0, 0.5, (0.0, 0.0, 10.0), "r", zones_seq=3,
                    zone_conflict="gcs:crane")
    assert decode_relay_point(encode_relay_point(rp)) == rp
    good = json.loads(encode_relay_point(rp))
    old = {k: v for k, v in good.items() if k not in ("zones_seq", "zone_conflict")}
    assert decode_relay_point(json.dumps(old)).zones_seq == 0  # an older publisher's payload
    for bad in ({"zones_seq": -1}, {"zones_seq": 1.5}, {"zones_seq": True}, {"zones_seq": "3"},
                {"zone_conflict": 7}, {"zone_conflict": "x" * 200}):
        with pytest.raises(RelayPointError, match=r"zones_seq|zone_conflict"):
            decode_relay_point(json.dumps({**good, **bad}))


def test_the_monitor_flags_a_relay_circle_on_a_zone_and_an_unchecked_set() -> None:
    st = MonitorState(ManualClock(100.0))
    st.on_relay_point(encode_relay_point(RP))
    got = st.snapshot()["relay_point"]
    assert got["crosses_no_fly"] is None and got["zones_behind"] is False  # no sets seen
    st.on_no_fly(m.encode_no_fly(zset(1, 100.0, ("crane", 275.0, 155.0, 20.0))))
    got = st.snapshot()["relay_point"]
    assert got["crosses_no_fly"] == "gcs:crane" and got["zones_behind"] is True
    moved = RelayPoint(250.0, 50.0, 43.0, 45.0, 0.82, (20.0, 30.0, 10.0), "case1", zones_seq=1)
    st.on_relay_point(encode_relay_point(moved))
    got = st.snapshot()["relay_point"]
    assert got["crosses_no_fly"] is None and got["zones_behind"] is False


def test_the_simulator_takes_each_new_point_once(tmp_path: Path) -> None:
    p = tmp_path / "relay_point.json"
    f = RelayPointFile(p)
    assert f.poll() is None  # not written yet
    p.write_text('{"relay_point": {"x_m": 1')  # half a file: ignored
    assert f.poll() is None
    doc = {"relay_point": RP.as_dict()}
    p.write_text(json.dumps(doc))
    assert f.poll()["x_m"] == 250.0
    assert f.poll() is None
    os.utime(p, ns=(0, 1))  # touched, same point: nothing new
    assert f.poll() is None
    p.write_text(json.dumps({"relay_point": {**RP.as_dict(), "y_m": 50.0}}))
    assert f.poll()["y_m"] == 50.0
    p.write_text(json.dumps({"relay_point": {**RP.as_dict(), "x_m": float("nan")}}))
    assert f.poll() is None


def test_the_commands_move_the_relay_off_a_zone_the_gcs_adds(tmp_path: Path) -> None:
    """Real processes, real Zenoh, the default map: relay-point publishes (250, 125) m for
    Case 1 (the chain's best circle), relay-gcs no-fly publishes the Fig. 8 zone at (275, 155)
    m, on that circle; the relay point moves to a circle clear of it by the margin."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    zf = tmp_path / "z.toml"
    zf.write_text('[[zone]]\nname = "fig8"\nx_m = 275\ny_m = 155\nradius_m = 20\n')
    out = tmp_path / "rp.json"
    got: list[RelayPoint] = []
    margin = load_default_params().companion.no_fly_margin_m
    rp_proc = subprocess.Popen(  # it listens; the test and relay-gcs no-fly connect to it
        [*RELAY_GCS, "relay-point", "--gcs", "20,30,10", "--case", "case1", "--no-chain",
         "--step", "2", "--publish", "--gcs-no-fly", "--mission", "rf", "--period", "0.2",
         "--out", str(out), "--listen", ep],
        env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    nf_proc = None
    try:
        with open_session(ZenohOptions(mode="peer", connect=(ep,))) as z:
            z.declare_subscriber(key_relay_point("rf"),
                                 lambda s: got.append(decode_relay_point(s.payload.to_bytes())))
            deadline = time.monotonic() + 120
            while not got and rp_proc.poll() is None and time.monotonic() < deadline:
                time.sleep(0.05)
            assert got, "no relay point published"
            first = got[-1]
            assert circle_clearance(first.x_m, first.y_m, first.radius_m,
                                    zones(("fig8", 275.0, 155.0, 20.0))).clearance_m < 0
            nf_proc = subprocess.Popen([*RELAY_GCS, "no-fly", str(zf), "--mission", "rf",
                                        "--period", "0.2", "--connect", ep],
                                       env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                       text=True)
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline and not (got[-1].zones_seq == 1
                                                       and not got[-1].zone_conflict):
                time.sleep(0.05)
            last = got[-1]
            seen = list(got)
    finally:
        for proc in (rp_proc, nf_proc):
            if proc is not None:
                proc.terminate()
        stdout, stderr = rp_proc.communicate(timeout=20)
        if nf_proc is not None:
            nf_proc.communicate(timeout=20)
    assert last.zones_seq == 1 and last.zone_conflict == "", (stdout, stderr)
    c = circle_clearance(last.x_m, last.y_m, last.radius_m, zones(("fig8", 275.0, 155.0, 20.0)))
    assert c.clearance_m >= margin, c
    assert 0.0 < last.coverage <= first.coverage
    assert json.loads(out.read_text())["relay_point"]["x_m"] == last.x_m
    assert "crosses zone gcs:fig8" in stdout and "moved for GCS set 1" in stdout
    print(f"RELAY FOLLOW: {first.x_m:.0f},{first.y_m:.0f} -> {last.x_m:.0f},{last.y_m:.0f} m, "
          f"clearance {c.clearance_m:.1f} m, {len(seen)} points received")


@pytest.mark.parametrize("extra, match", [
    (["--gcs-no-fly"], "--gcs-no-fly needs --publish"),
    (["--publish", "--period", "0"], "--period must be positive"),
])
def test_bad_follow_arguments_are_clear_errors(capsys, extra, match) -> None:
    from gcs_bridge.cli import main

    assert main(["relay-point", "--gcs", "0,0", "--case", "case1", *extra]) == 2
    assert match in capsys.readouterr().err
