"""The sim world: pacing, background thread, the Zenoh sim clock, and ``relay-sim vehicle``."""

from __future__ import annotations

import itertools
import math
import socket
import threading
import time

import pytest
from pymavlink import mavutil

from companion import messages as m
from companion.zenoh_session import ZenohOptions, open_session
from sim.autopilot.core import VehicleConfig
from sim.cli import main as relay_sim
from sim.world import World


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _cfg(**kw: object) -> VehicleConfig:
    base: dict[str, object] = dict(udp_port=0, tcp_port=-1, boot_delay_s=0.0, start="air")
    base.update(kw)
    return VehicleConfig(**base)  # type: ignore[arg-type]


def test_world_publishes_sim_clock_on_zenoh() -> None:
    ep = f"tcp/127.0.0.1:{_free_port()}"
    got: list[float] = []
    ev = threading.Event()
    with open_session(ZenohOptions(mode="peer", listen=(ep,))) as sub:
        def on(sample) -> None:  # type: ignore[no-untyped-def]
            got.append(m.decode_sim_clock(sample.payload.to_bytes()))
            if got[-1] > 2.0:
                ev.set()

        sub.declare_subscriber(m.key_sim_clock("simclock-test"), on)
        with World([_cfg()], speedup=None, mission="simclock-test",
                   zenoh_options=ZenohOptions(mode="peer", connect=(ep,))) as w:
            for _ in range(200):
                w.run_for(0.2)
                if ev.wait(0.01):
                    break
            t_world = w.t_s
    assert got, "no sim clock received"
    assert got == sorted(got)  # monotonic
    assert 0.0 < got[-1] <= t_world + 1e-6
    steps = [b - a for a, b in itertools.pairwise(got)]
    assert min(steps) > 0.0 and max(steps) < 0.2  # published every 50 ms of sim time


def test_background_world_with_speedup_keeps_sim_time_ahead_of_wall() -> None:
    with World([_cfg()], speedup=8.0) as w:
        c = mavutil.mavlink_connection(f"udpout:127.0.0.1:{w.vehicles[0].udp_port}",
                                       source_system=255, source_component=191)
        c.mav.heartbeat_send(18, 8, 0, 0, 0)
        w.start()
        w.wait_sim(2.0)
        hb = c.recv_match(type="HEARTBEAT", blocking=True, timeout=5.0)
        assert hb is not None and hb.get_srcSystem() == 1
        st = c.recv_match(type="SYSTEM_TIME", blocking=True, timeout=5.0)
        assert st is not None and st.time_boot_ms > 0
        w.stop()
        t = w.t_s
        time.sleep(0.05)
        assert w.t_s == t  # stopped means stopped
        c.close()


def test_world_refuses_bad_settings() -> None:
    with pytest.raises(ValueError, match="speedup"):
        World([_cfg()], speedup=0.0)
    with pytest.raises(ValueError, match="at least one"):
        World([])
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        busy = s.getsockname()[1]
        from sim.mavlink_endpoint import EndpointError

        with pytest.raises(EndpointError, match="cannot open"):
            World([_cfg(udp_port=busy)])


def test_relay_sim_vehicle_runs_and_refuses_bad_arguments(capsys: pytest.CaptureFixture[str]) -> None:
    assert relay_sim(["vehicle", "--speedup", "max", "--duration", "12", "--udp-port", "0",
                      "--tcp-port", "-1", "--start", "air", "--boot-delay", "1"]) == 0
    out = capsys.readouterr().out
    assert "sysid 1 (ardupilot)" in out and "GUIDED armed" in out
    assert relay_sim(["vehicle", "--personality", "px4", "--speedup", "max", "--duration", "1",
                      "--udp-port", "0", "--tcp-port", "-1", "--quiet"]) == 0
    assert relay_sim(["vehicle", "--count", "2", "--udp-port", "0"]) == 2
    assert relay_sim(["vehicle", "--param", "NO_SUCH=1", "--udp-port", "0",
                      "--tcp-port", "-1", "--duration", "1"]) == 2
    with pytest.raises(SystemExit):
        relay_sim(["vehicle", "--wind", "99"])
    with pytest.raises(SystemExit):
        relay_sim(["vehicle", "--speedup", "fast"])


def test_scenario_gust_hits_at_its_sim_time() -> None:
    from sim.fdm import Gust

    with pytest.raises(ValueError, match="gust speed"):
        Gust(1.0, 50.0)
    with pytest.raises(ValueError, match="AT_S"):
        Gust.parse("5")
    cfg = _cfg(gusts=(Gust.parse("3,6,0"),))  # 6 m/s from the north at t = 3 s
    with World([cfg], speedup=None) as w:
        v = w.vehicles[0].vehicle
        drift = []  # ground velocity minus air velocity (north): the air mass's motion
        while w.t_s < 6.0:
            w.step()
            st = v.state()
            air_n = st.airspeed_m_s * math.cos(st.yaw_rad) * math.cos(st.pitch_rad)
            drift.append((w.t_s, st.v_north_m_s - air_n))
        assert max(abs(d) for t, d in drift if 1.0 < t < 2.9) < 1.0
        during = [d for t, d in drift if 4.2 < t < 5.8]
        assert max(during) < -4.0 and min(during) > -8.5  # ~6 m/s (alpha, beta aside)


def test_runs_are_repeatable_per_seed() -> None:
    from sim.fdm import Wind

    def run(seed: int) -> tuple[float, float, float]:
        cfg = _cfg(tcp_port=-1, udp_port=-1, wind=Wind(6.0, 200.0, "moderate"), seed=seed)
        with World([cfg], speedup=None) as w:
            w.run_for(6.0, paced=False)
            s = w.states()[0]
            return s.lat_deg, s.lon_deg, s.roll_rad

    a, b, c = run(7), run(7), run(8)
    assert a == b  # bit-identical: simulator time, not wall time, drives everything
    assert a != c  # the seed drives the turbulence
