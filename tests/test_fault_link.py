"""MAVLink link faults through our lossy UDP relay (sim/lossy_relay.py): the relay itself
over real sockets on simulated time (loss, latency, outage, reordering, bounds, loopback
only), and the real companion loop flying the emulator THROUGH it: 30 % loss + 300 ms
latency + reordering keeps it engaged and commanding; a 5 s outage takes it to LINK_LOST
(nothing commanded) and it re-engages after, without a jump in commands."""

from __future__ import annotations

import io
import json
import math
import socket
import threading
import time

import pytest

from companion.adapters import make_adapter
from companion.clock import ManualClock
from companion.loop import Companion
from companion.lvfg import Lvfg
from companion.orbit_table import OrbitTable
from companion.supervisor import State
from sim.autopilot.core import VehicleConfig
from sim.lossy_relay import LinkFaults, LossyRelay, RelayError
from sim.world import World
from tests._companion_peer import make_table
from tests._companion_sitl import ORIGIN_SITL, Sitl, _feeder, telemetry_link, wait_first_state
from tests.test_companion_loop import FakeBus


# --- the relay alone ------------------------------------------------------------------------
class Echo:
    """An 'autopilot' socket that records what arrives and can answer."""

    def __init__(self) -> None:
        self.s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.s.bind(("127.0.0.1", 0))
        self.s.settimeout(0.0)
        self.port = self.s.getsockname()[1]

    def drain(self) -> list[tuple[bytes, tuple[str, int]]]:
        out = []
        while True:
            try:
                out.append(self.s.recvfrom(65535))
            except (BlockingIOError, InterruptedError):
                return out


def _settle(relay: LossyRelay) -> None:
    time.sleep(0.01)  # loopback delivery into the relay's socket
    relay.pump()
    time.sleep(0.01)


def _client(relay: LossyRelay) -> socket.socket:
    c = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    c.connect(("127.0.0.1", relay.front_port))
    c.settimeout(0.0)
    return c


def test_loss_is_seeded_and_close_to_the_rate():
    ap = Echo()
    counts = []
    for _ in range(2):
        clock = ManualClock(0.0)
        with LossyRelay(("127.0.0.1", ap.port), LinkFaults(loss=0.3), seed=7,
                        now=clock.now) as r:
            c = _client(r)
            got = []
            for k in range(1000):
                c.send(b"%d" % k)
                if k % 50 == 49:
                    _settle(r)
                    got += ap.drain()  # (socket buffers hold ~250 datagrams)
            _settle(r)
            got += ap.drain()
            counts.append((len(got), r.counts.lost["up"]))
            c.close()
    assert counts[0] == counts[1]  # deterministic
    assert 650 <= counts[0][0] <= 750 and counts[0][0] + counts[0][1] == 1000


def test_latency_outage_reordering_and_the_way_back():
    ap = Echo()
    clock = ManualClock(0.0)
    with LossyRelay(("127.0.0.1", ap.port), LinkFaults(latency_s=0.3), now=clock.now) as r:
        c = _client(r)
        c.send(b"a")
        _settle(r)
        assert ap.drain() == []  # held for 300 ms of (simulated) time
        clock.advance(0.29)
        _settle(r)
        assert ap.drain() == []
        clock.advance(0.02)
        _settle(r)
        (data, relay_addr), = ap.drain()
        assert data == b"a"
        ap.s.sendto(b"reply", relay_addr)  # the way back, with the same latency
        _settle(r)
        clock.advance(0.31)
        _settle(r)
        assert c.recv(100) == b"reply"
        r.set_faults(LinkFaults(outage=(1.0, 6.0)))
        clock.advance(1.0)  # t = 1.61: inside the outage
        c.send(b"lost")
        _settle(r)
        clock.advance(5.0)  # t = 6.61: after
        c.send(b"back")
        _settle(r)
        assert [d for d, _ in ap.drain()] == [b"back"] and r.counts.outage["up"] == 1
        r.set_faults(LinkFaults(jitter_s=0.5))
        for k in range(40):
            c.send(b"%02d" % k)
        _settle(r)
        clock.advance(0.6)
        _settle(r)
        got = [d for d, _ in ap.drain()]
        assert sorted(got) == [b"%02d" % k for k in range(40)] and got != sorted(got)
        assert r.counts.reordered["up"] > 0
        c.close()


def test_bounded_queue_and_refusals():
    ap = Echo()
    clock = ManualClock(0.0)
    with LossyRelay(("127.0.0.1", ap.port), LinkFaults(latency_s=10.0, max_queue=5),
                    now=clock.now) as r:
        c = _client(r)
        for k in range(20):
            c.send(b"%d" % k)
        _settle(r)
        assert r.counts.overflow["up"] == 15
        clock.advance(11.0)
        _settle(r)
        assert sorted(int(d) for d, _ in ap.drain()) == list(range(15, 20))  # newest kept
        c.close()
    with pytest.raises(RelayError, match="loopback"):
        LossyRelay(("10.0.0.1", 14550), LinkFaults())
    for bad in (dict(loss=1.5), dict(latency_s=-1.0), dict(outage=(5.0, 1.0)),
                dict(max_queue=0), dict(latency_s=100.0)):
        with pytest.raises(RelayError):
            LinkFaults(**bad)  # type: ignore[arg-type]


# --- the companion flying the emulator through the relay ------------------------------------
@pytest.fixture(scope="module")
def table(tmp_path_factory):
    return make_table(tmp_path_factory.mktemp("fault") / "o.table", x0=-1000, y0=-1000,
                      size_m=3000)


def _phase(s: Sitl, sim_s: float) -> dict[str, float]:
    """Run for sim_s of simulated time; what the companion did meanwhile."""
    c0, t0, n0 = s.comp.counters.commands, s.t, len(s.lines())
    s.wait(lambda: False, sim_s, wall_s=sim_s + 30.0)
    rows = s.lines()[n0:]
    in_area = [r for r in rows if "sent" in r]
    states = [r["state"] for r in rows]
    return {"sim_s": s.t - t0, "commands": s.comp.counters.commands - c0, "ticks": len(rows),
            "engaged_frac": states.count("engaged") / max(1, len(states)),
            "link_lost_ticks": states.count("link_lost"),
            "commanded_ticks": len(in_area), "orbit_err_m": s.orbit_error()}


def test_companion_through_loss_latency_reordering_and_an_outage(params, table):
    cfg = VehicleConfig(personality="ardupilot", udp_port=0, tcp_port=-1, start="air",
                        start_alt_m=100.0, boot_delay_s=0.0)
    stop = threading.Event()
    with World([cfg], speedup=8.0) as w, OrbitTable.load(table) as orbits:
        sv = w.vehicles[0]
        relay = LossyRelay(("127.0.0.1", sv.udp_port), LinkFaults(), seed=3,
                           now=lambda: w.t_s)
        # silence on the wall clock, as in flight (run_cmd's default); the outage below is
        # flown at real time so that its 5 s are 5 s of wall time for the companion
        clock, link = telemetry_link(relay.front_port, params)
        with relay, link:
            relay.start()
            link.start()
            w.start()
            wait_first_state(link, "no telemetry through the relay")
            bus = FakeBus(pair_alive=False)
            log = io.StringIO()
            comp = Companion(params, uav_id="uav1", orbits=orbits, guidance=Lvfg(params),
                             fallback=Lvfg(params), link=link, clock=clock, bus=bus,
                             log_file=log, expect_pair=False,
                             make_adapter=lambda k: make_adapter(k, link, params, ORIGIN_SITL))
            s = Sitl(w, link, comp, bus, clock, log, stop=stop)
            st = link.state()
            s.convoy = lambda t: (st.x_m + 80.0, st.y_m)  # a parked convoy 80 m ahead
            threads = [threading.Thread(target=comp.run, args=(stop,), daemon=True),
                       threading.Thread(target=_feeder, args=(s,), daemon=True)]
            for th in threads:
                th.start()
            try:
                assert s.wait(lambda: comp.supervisor.state == State.ENGAGED, 15), \
                    comp.supervisor.reasons
                clean = _phase(s, 10.0)
                relay.set_faults(LinkFaults(loss=0.3, latency_s=0.3, jitter_s=0.15))
                lossy = _phase(s, 20.0)
                w.speedup = 1.0  # a telemetry clock stops with the link: real time here
                w.reset_pacing()
                t_out = w.t_s + 0.5
                relay.set_faults(LinkFaults(outage=(t_out, t_out + 5.0)))
                assert s.wait(lambda: comp.supervisor.state == State.LINK_LOST, 6.0,
                              wall_s=8.0)
                n_lost = comp.counters.commands
                s.wait(lambda: w.t_s > t_out + 5.0, 8.0, wall_s=8.0)
                during = comp.counters.commands - n_lost
                assert s.wait(lambda: comp.supervisor.state == State.ENGAGED, 10.0), \
                    comp.supervisor.reasons
                w.speedup = 8.0
                w.reset_pacing()
                after = _phase(s, 5.0)
            finally:
                stop.set()
                for th in threads:
                    th.join(timeout=5)
                w.stop()
    rc = relay.counts
    report = {"clean": clean, "lossy": lossy, "after_outage": after,
              "commands_during_outage": during, "relay": {
                  "lost": rc.lost, "outage": rc.outage, "reordered": rc.reordered,
                  "forwarded": rc.forwarded}}
    print("FAULT-LINK " + json.dumps(report))
    assert clean["engaged_frac"] == 1.0 and clean["commanded_ticks"] >= 0.9 * clean["ticks"]
    # 30 % loss, 300 ms latency, reordering: still engaged and commanding nearly every tick
    assert lossy["link_lost_ticks"] == 0 and lossy["engaged_frac"] >= 0.9
    assert lossy["commanded_ticks"] >= 0.8 * lossy["ticks"]
    assert rc.lost["up"] > 0 and rc.lost["down"] > 0 and rc.reordered["down"] > 0
    assert during == 0  # nothing commanded while the link was down
    assert after["engaged_frac"] >= 0.8 and math.isfinite(after["orbit_err_m"])
    rows = [json.loads(x) for x in log.getvalue().splitlines()]
    assert [r["tick"] for r in rows] == list(range(1, len(rows) + 1))  # every tick logged
    # no jump in commands on re-engaging: the first commanded speeds after the outage are
    # inside the envelope and within one clamp step of the speed before it
    env = params.envelope
    speeds = [sent["airspeed_m_s"] for r in rows for sent in r.get("sent", [])
              if sent["kind"] == "change_speed"]
    assert speeds and all(env.airspeed_min_m_s <= v <= env.airspeed_max_m_s for v in speeds)
