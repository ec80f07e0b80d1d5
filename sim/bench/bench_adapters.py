"""Which adapter method flies the orbit best: the measurement behind the adapter defaults.

One emulated vehicle (sim.world, JSBSim) per run, the real MavlinkLink over UDP on 127.0.0.1,
the companion loop on telemetry time with the NMPC (LVFG approach), a convoy driving east at
4 m/s with the orbit 30 m north of it at 80 m. Reported: mean |r - r_d| and mean height error
over the last 40 s of ``sim_s``, for ArduPlane turn = roll | heading x climb = altitude |
pitch, and PX4 attitude+thrust | position+velocity.
"""

from __future__ import annotations

import io
import json
import math
import threading
import time
from typing import Any

import numpy as np

from companion import messages as m
from companion.adapters import make_adapter
from companion.clock import ExternalClock
from companion.datatypes import OrbitLookup
from companion.frames import GeoOrigin
from companion.loop import Companion
from companion.lvfg import Lvfg
from companion.mavlink_link import MavlinkLink, parse_connection
from companion.nmpc import Nmpc
from companion.params import load_default_params
from companion.zenoh_link import Received
from sim.autopilot.core import DEFAULT_HOME, VehicleConfig
from sim.world import World

COMBOS = [("ardupilot", "roll", "altitude", ""), ("ardupilot", "heading", "altitude", ""),
          ("ardupilot", "roll", "pitch", ""), ("ardupilot", "heading", "pitch", ""),
          ("px4", "", "", "attitude"), ("px4", "", "", "position")]


class _Orbits:
    def lookup(self, xy: Any) -> OrbitLookup:
        xy = np.asarray(xy, dtype=float)
        n = len(xy)
        return OrbitLookup(xy + np.array([0.0, 30.0]), np.full(n, 80.0), np.zeros(n),
                           np.ones(n, dtype=bool))


class _Bus:
    pair_alive = False

    def __init__(self) -> None:
        self.tracks: list[Received] = []
        self.lock = threading.Lock()

    def take_tracks(self) -> list[Any]:
        with self.lock:
            out, self.tracks = self.tracks, []
        return out

    def pair_plan(self) -> Any:
        return None

    def no_fly_set(self) -> Any:
        return None

    def publish_plan(self, msg: Any) -> bool:
        return True

    def publish_status(self, msg: Any) -> bool:
        return True

    def counters_copy(self) -> dict[str, int]:
        return {}


SCENARIOS = [(60.0, -70.0), (-80.0, 100.0), (150.0, 0.0)]  # convoy start from the UAV (m)


def fly(personality: str, turn: str, climb: str, method: str, sim_s: float,
        speedup: float = 8.0, start: tuple[float, float] = SCENARIOS[0]) -> dict[str, float]:
    p = load_default_params()
    origin = GeoOrigin(*DEFAULT_HOME)
    cfg = VehicleConfig(personality=personality, udp_port=0, tcp_port=-1, start="air",
                        start_alt_m=100.0, boot_delay_s=0.0)
    with World([cfg], speedup=speedup) as w:
        clock = ExternalClock(wall_timeout_s=2.0)
        link = MavlinkLink(parse_connection(f"udpout:127.0.0.1:{w.vehicles[0].udp_port}"),
                           clock=clock, origin=origin, on_time=clock.set, use_telemetry_time=True)
        with link:
            link.start()
            w.start()
            t0 = time.monotonic()
            while link.state() is None and time.monotonic() - t0 < 20:
                time.sleep(0.02)
            st = link.state()
            if st is None:
                raise RuntimeError("no telemetry from the emulator")
            bus, log = _Bus(), io.StringIO()
            comp = Companion(
                p, uav_id="uav1", orbits=_Orbits(), guidance=Nmpc(p), fallback=Lvfg(p),
                link=link, clock=clock, bus=bus, log_file=log, expect_pair=False,
                make_adapter=lambda k: make_adapter(
                    k, link, p, origin, ardupilot_turn=turn or "roll",
                    ardupilot_climb=climb or "altitude", px4_method=method or "attitude"))
            stop = threading.Event()
            x0, y0, tc = st.x_m + start[0], st.y_m + start[1], clock.now()

            def feeder() -> None:
                seq = 0
                while not stop.is_set():
                    t = clock.now()
                    seq += 1
                    rec = tuple(m.TrackPoint(t - d, x0 + 4.0 * (t - d - tc), y0)
                                for d in (1.5, 1.0, 0.5, 0.0))
                    with bus.lock:
                        bus.tracks.append(Received(m.ConvoyTrackMsg(seq, t, rec), t))
                    clock.sleep_until(t + 0.5)

            threads = [threading.Thread(target=comp.run, args=(stop,), daemon=True),
                       threading.Thread(target=feeder, daemon=True)]
            for th in threads:
                th.start()
            if personality == "px4":  # the operator enables OFFBOARD
                clock.sleep_until(clock.now() + 2.0)
                link.command_long(176, 1.0, 6.0, 0.0)
            t_end = clock.now() + sim_s
            while clock.now() < t_end and w.error is None:
                time.sleep(0.05)
            stop.set()
            for th in threads:
                th.join(timeout=5)
            w.stop()
    lines = [json.loads(x) for x in log.getvalue().splitlines()]
    t_last = lines[-1]["t"]
    tail = [x for x in lines if x["t"] > t_last - 40 and "uav" in x and "orbit0" in x]
    r_err = [abs(math.hypot(x["uav"][0] - x["orbit0"][0], x["uav"][1] - x["orbit0"][1]) - 45.0)
             for x in tail]
    h_err = [abs(x["uav"][2] - x["orbit0"][2]) for x in tail]
    released = sum(1 for x in lines if x["state"] == "released")
    return {"orbit_err_m": float(np.mean(r_err)), "height_err_m": float(np.mean(h_err)),
            "orbit_err_p95_m": float(np.percentile(r_err, 95)),
            "released_ticks": float(released), "n": float(len(tail))}


def run(quick: bool) -> dict[str, Any]:
    sim_s = 60.0 if quick else 90.0
    scen = SCENARIOS[:1] if quick else SCENARIOS
    rows: list[list[Any]] = []
    raw: dict[str, Any] = {}
    for pers, turn, climb, method in COMBOS:
        name = f"{pers} {turn}/{climb}" if pers == "ardupilot" else f"px4 {method}"
        rs = [fly(pers, turn, climb, method, sim_s, start=sc) for sc in scen]
        raw[name] = rs
        med = float(np.median([r["orbit_err_m"] for r in rs]))
        p95 = float(max(r["orbit_err_p95_m"] for r in rs))
        hgt = float(np.median([r["height_err_m"] for r in rs]))
        rows.append([f"{name}: orbit error, median of {len(rs)} runs' means", round(med, 1), "m"])
        rows.append([f"{name}: orbit error p95, worst run", round(p95, 1), "m"])
        rows.append([f"{name}: height error, median", round(hgt, 1), "m"])
    return {"table": rows, "runs": raw, "sim_s": sim_s}
