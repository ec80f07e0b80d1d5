"""Vehicle-side faults in SITL (ArduPlane emulator with JSBSim, real MavlinkLink over UDP,
the real companion loop): 8 m/s wind with turbulence and a gust plus GPS noise (injected
by sim.faults.GpsNoise in our relay) keeps the companion engaged and every command in the
envelope; the companion killed mid-flight and restarted picks up again, engaged within a few ticks, at
the same speed, its first roll commands slewing from the aircraft's bank (no jump)."""

from __future__ import annotations

import io
import itertools
import math
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import pytest

from companion.adapters import make_adapter
from companion.clock import ExternalClock
from companion.loop import Companion
from companion.lvfg import Lvfg
from companion.mavlink_link import MavlinkLink, parse_connection
from companion.orbit_table import OrbitTable
from companion.supervisor import State
from sim.autopilot.core import VehicleConfig
from sim.faults import GpsNoise
from sim.fdm import Gust, Wind
from sim.lossy_relay import LinkFaults, LossyRelay
from sim.world import World
from tests._companion_peer import make_table
from tests._companion_sitl import ORIGIN_SITL, Sitl, _feeder
from tests.test_companion_loop import FakeBus


@pytest.fixture(scope="module")
def table(tmp_path_factory):
    return make_table(tmp_path_factory.mktemp("veh") / "o.table", x0=-1500, y0=-1500,
                      size_m=3000)


@contextmanager
def companion(params, world: World, orbits: OrbitTable, port: int,
              convoy: tuple[float, float] | None = None) -> Iterator[Sitl]:
    """One companion 'process' (link + loop + track feeder threads) on ``port``."""
    stop = threading.Event()
    clock = ExternalClock(wall_timeout_s=1.0)
    link = MavlinkLink(parse_connection(f"udpout:127.0.0.1:{port}"), clock=clock,
                       origin=ORIGIN_SITL, on_time=clock.set, use_telemetry_time=True,
                       silence_clock=clock, timeout_s=params.companion.mavlink_timeout_s)
    with link:
        link.start()
        end = time.monotonic() + 20
        while link.state() is None and time.monotonic() < end:
            time.sleep(0.02)
        assert link.state() is not None, "no telemetry"
        bus = FakeBus(pair_alive=False)
        log = io.StringIO()
        comp = Companion(params, uav_id="uav1", orbits=orbits, guidance=Lvfg(params),
                         fallback=Lvfg(params), link=link, clock=clock, bus=bus, log_file=log,
                         expect_pair=False,
                         make_adapter=lambda k: make_adapter(k, link, params, ORIGIN_SITL))
        s = Sitl(world, link, comp, bus, clock, log, stop=stop)
        st = link.state()
        c = convoy or (st.x_m + 80.0, st.y_m)
        s.convoy = lambda t: c
        threads = [threading.Thread(target=comp.run, args=(stop,), daemon=True),
                   threading.Thread(target=_feeder, args=(s,), daemon=True)]
        for th in threads:
            th.start()
        try:
            yield s
        finally:
            stop.set()
            for th in threads:
                th.join(timeout=5)


def _sent(rows: list[dict[str, Any]], kind: str) -> list[dict[str, Any]]:
    return [x for r in rows for x in r.get("sent", []) if x["kind"] == kind]


def test_wind_gusts_turbulence_and_gps_noise(params, table):
    env = params.envelope
    cfg = VehicleConfig(personality="ardupilot", udp_port=0, tcp_port=-1, start="air",
                        start_alt_m=100.0, boot_delay_s=0.0, seed=5,
                        wind=Wind(speed_m_s=8.0, from_deg=270.0, turbulence="light"),
                        gusts=(Gust(at_s=40.0, speed_m_s=6.0, from_deg=200.0),))
    noise = GpsNoise(sigma_m=2.0, seed=9)
    with World([cfg], speedup=8.0) as w, OrbitTable.load(table) as orbits:
        assert w.vehicles[0].udp_port is not None
        relay = LossyRelay(("127.0.0.1", w.vehicles[0].udp_port), LinkFaults(),
                           now=lambda: w.t_s, transform_down=noise)
        with relay:
            relay.start()
            w.start()
            with companion(params, w, orbits, relay.front_port) as s:
                assert s.wait(lambda: s.comp.supervisor.state == State.ENGAGED, 15)
                errs = []
                t_end = s.t + 50.0  # includes the gust at 40 s
                while s.t < t_end:
                    s.wait(lambda: False, 1.0)
                    errs.append(s.orbit_error())
                rows = s.lines()
            w.stop()
    assert noise.noised > 100  # the noise really went in
    late = [r for r in rows if r["t"] > rows[0]["t"] + 20]
    states = [r["state"] for r in late]
    assert states.count("engaged") >= 0.9 * len(states), set(states)
    assert sum(1 for r in late if "sent" in r) >= 0.9 * len(late)
    speeds = [x["airspeed_m_s"] for x in _sent(rows, "change_speed")]
    rolls = [x["roll_rad"] for x in _sent(rows, "attitude_override")]
    assert speeds and all(env.airspeed_min_m_s <= v <= env.airspeed_max_m_s for v in speeds)
    assert rolls and all(abs(r) <= math.radians(env.bank_max_deg) + 1e-4 for r in rolls)  # (log: 4 dp)
    e = np.array(errs[10:])
    print(f"FAULT-WIND orbit err p50 {np.median(e):.1f} m p90 {np.percentile(e, 90):.1f} m")
    # still orbiting the right place (measured p50 18-36 m, p90 48-71 m: the wind is 40 %
    # of the airspeed; see docs/reliability.md)
    assert np.median(e) < 2.0 * params.orbit.r_d_m


class BankRecorder:
    """The aircraft's true bank (JSBSim ground truth, not telemetry) against simulator time."""

    def __init__(self, world: World) -> None:
        self.world = world
        self.rows: list[tuple[float, float]] = []
        self._stop = threading.Event()
        self._th = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            st = self.world.states()[0]
            self.rows.append((st.t_s, st.roll_rad))
            time.sleep(0.005)

    def __enter__(self) -> BankRecorder:
        self._th.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._th.join(timeout=5)

    def at(self, t_s: float) -> float:
        t = np.array([r[0] for r in self.rows])
        return float(np.interp(t_s, t, [r[1] for r in self.rows]))


def test_companion_killed_and_restarted_mid_flight_picks_up_without_a_jump(params, table):
    cfg = VehicleConfig(personality="ardupilot", udp_port=0, tcp_port=-1, start="air",
                        start_alt_m=100.0, boot_delay_s=0.0)
    rate = math.radians(params.companion.engage_bank_rate_deg_s)
    step = rate * params.companion.tick_s
    with World([cfg], speedup=8.0) as w, OrbitTable.load(table) as orbits, \
            BankRecorder(w) as truth:
        port = w.vehicles[0].udp_port
        assert port is not None
        w.start()
        with companion(params, w, orbits, port) as a:
            convoy = a.convoy(0.0) if a.convoy else None
            assert a.wait(lambda: a.comp.supervisor.state == State.ENGAGED, 15)
            a.wait(lambda: False, 20.0)
            rows_a = a.lines()
        t_kill = w.t_s
        while w.t_s < t_kill + 2.0:  # dead for 2 s of simulator time
            time.sleep(0.02)
        with companion(params, w, orbits, port, convoy=convoy) as b:
            assert b.wait(lambda: b.comp.supervisor.state == State.ENGAGED, 5.0), \
                b.comp.supervisor.reasons
            b.wait(lambda: False, 20.0)
            rows_b = b.lines()
            err_b = b.orbit_error()
        w.stop()
    first_engaged = next(i for i, r in enumerate(rows_b) if r["state"] == "engaged")
    assert first_engaged <= 4  # engaged within 2 s of starting
    ra = [x["roll_rad"] for x in _sent(rows_a, "attitude_override")]
    ob = [(r["t"], x) for r in rows_b for x in r.get("sent", [])
          if x["kind"] == "attitude_override" and "bank_measured_rad" in x]
    rb = [x["roll_rad"] for _, x in ob]
    va = [x["airspeed_m_s"] for x in _sent(rows_a, "change_speed")]
    vb = [x["airspeed_m_s"] for x in _sent(rows_b, "change_speed")]
    t0, first = ob[0]
    true0 = truth.at(t0)
    slewed = sum(1 for _, x in ob if "bank_slew" in x.get("clamped", []))
    steps_a = np.degrees(np.abs(np.diff(ra)))  # the steps of a companion in normal flight
    print(f"FAULT-RESTART gap {t0 - rows_a[-1]['t']:.1f} s; "
          f"roll command before {math.degrees(ra[-1]):.1f} deg; after: aircraft "
          f"bank {math.degrees(first['bank_measured_rad']):.1f} deg measured, "
          f"{math.degrees(true0):.1f} deg true, first command {math.degrees(rb[0]):.1f} deg, "
          f"{slewed} slewed commands (companion a, whole run: steps p50 {np.median(steps_a):.1f}, "
          f"p95 {np.percentile(steps_a, 95):.1f}, max {steps_a.max():.1f} deg); speed {va[-1]:.1f} -> {vb[0]:.1f} m/s; "
          f"orbit err after {err_b:.1f} m")
    # No jump: the first command of the restarted companion is within one slew step
    # (engage_bank_rate_deg_s x tick_s) of the aircraft's bank (as measured, and as JSBSim
    # has it, give or take the telemetry's age), and every later one within rate x dt of
    # the one before until the command is reached (log: 4 dp).
    assert abs(rb[0] - first["bank_measured_rad"]) <= step + 1e-3
    assert abs(rb[0] - true0) <= step + math.radians(5.0)
    for (ta, xa), (tb, xb) in itertools.pairwise(ob):
        if "bank_slew" in xb.get("clamped", []):
            dt = min(tb - ta, params.companion.tick_s)
            assert abs(xb["roll_rad"] - xa["roll_rad"]) <= rate * dt + 1e-3, (ta, tb)
    assert abs(vb[0] - va[-1]) <= 1.0  # the speed picks up where it was
    assert all(abs(r) <= math.radians(params.envelope.bank_max_deg) + 1e-4 for r in ra + rb)
    assert err_b < params.orbit.r_d_m
