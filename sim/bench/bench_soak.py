"""Soak: a long mission in faster-than-real-time SITL (two hours of simulator time; ten
minutes with --quick). One ArduPlane emulator (JSBSim) paced at ``SPEEDUP`` x real time,
the real companion loop (LVFG guidance, the real adapter, MavlinkLink over UDP on
127.0.0.1, a real orbit table) on telemetry time, a convoy circling the table's middle.
Optionally through the lossy relay with loss, latency and periodic outages (``FAULTS``).

Measured: resident memory after warm-up and at the end (growth %), ticks vs the number
expected from simulator time, the tick log (every tick number present, in order), the
companion's wall-clock cost per tick against the 0.5 s deadline (a miss = cost above
tick_s; nothing is injected, so any miss counts), the loop's own overrun/missed-tick
counters (on simulator time: at SPEEDUP x a wall hiccup of d s is d*SPEEDUP sim s).

Run: ``.venv/bin/python -m sim.bench soak`` (or ``--quick``).
"""

from __future__ import annotations

import gc
import json
import math
import resource
import statistics
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from companion import messages as m
from companion.adapters import make_adapter
from companion.clock import ExternalClock
from companion.frames import GeoOrigin
from companion.loop import Companion
from companion.lvfg import Lvfg
from companion.mavlink_link import MavlinkLink, parse_connection
from companion.orbit_table import GridSpec, OrbitTable, write_table
from companion.params import load_default_params
from companion.zenoh_link import Received
from sim.autopilot.core import DEFAULT_HOME, VehicleConfig
from sim.world import World

SPEEDUP = 20.0
TICK_DEADLINE_S = 0.5


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return float(line.split()[1]) / 1024.0
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # pragma: no cover


def _table(path: Path, origin: GeoOrigin) -> None:
    step, n = 20.0, 121  # 2.4 km square around the origin
    grid = GridSpec(-1200.0, -1200.0, step, n, n)
    off = np.broadcast_to(np.array([0.0, 30.0]), (n, n, 2)).copy()
    write_table(path, grid=grid, centre_offset_m=off, height_m=np.full((n, n), 90.0),
                height_std_m=np.zeros((n, n)), valid=np.ones((n, n), dtype=bool),
                map_hash="soak", params_hash="soak", height_inflate_std=0.0,
                meta={"origin": {"lat_deg": origin.lat_deg, "lon_deg": origin.lon_deg,
                                 "alt_m": origin.alt_m}})


class _Bus:
    """Tracks in (from the feeder); plans/status encoded (what a real bus would publish)."""

    pair_alive = False

    def __init__(self) -> None:
        self.tracks: list[Any] = []
        self.lock = threading.Lock()
        self.published = 0

    def take_tracks(self) -> list[Any]:
        with self.lock:
            out, self.tracks = self.tracks, []
        return out

    def pair_plan(self) -> Any:
        return None

    def publish_plan(self, msg: m.PlanMsg) -> bool:
        m.encode_plan(msg)
        self.published += 1
        return True

    def publish_status(self, msg: m.StatusMsg) -> bool:
        m.encode_status(msg)
        return True

    def counters_copy(self) -> dict[str, int]:
        return {}


def run(quick: bool) -> dict[str, Any]:
    sim_s = 600.0 if quick else 7200.0
    params = load_default_params()
    origin = GeoOrigin(*DEFAULT_HOME)
    tmp = Path(tempfile.mkdtemp(prefix="soak-"))
    _table(tmp / "soak.table", origin)
    log_path = tmp / "ticks.jsonl"
    cfg = VehicleConfig(personality="ardupilot", udp_port=0, tcp_port=-1, start="air",
                        start_alt_m=100.0, boot_delay_s=0.0)
    stop = threading.Event()
    costs: list[float] = []
    with World([cfg], speedup=SPEEDUP) as w, OrbitTable.load(tmp / "soak.table") as orbits, \
            log_path.open("w") as log_file:
        sv = w.vehicles[0]
        clock = ExternalClock(wall_timeout_s=1.0)
        link = MavlinkLink(parse_connection(f"udpout:127.0.0.1:{sv.udp_port}"), clock=clock,
                           origin=origin, on_time=clock.set, use_telemetry_time=True,
                           timeout_s=params.companion.mavlink_timeout_s)
        with link:
            link.start()
            w.start()
            t_wall = time.monotonic()
            while link.state() is None and time.monotonic() - t_wall < 30:
                time.sleep(0.05)
            bus = _Bus()
            comp = Companion(params, uav_id="uav1", orbits=orbits, guidance=Lvfg(params),
                             fallback=Lvfg(params), link=link, clock=clock, bus=bus,
                             log_file=log_file, expect_pair=False, cost_timer=time.perf_counter,
                             make_adapter=lambda k: make_adapter(k, link, params, origin))

            def feeder() -> None:
                seq = 0
                while not stop.is_set():
                    t = clock.now()
                    seq += 1
                    pts = tuple(m.TrackPoint(t - d, 300.0 * math.cos((t - d) / 60.0),
                                             300.0 * math.sin((t - d) / 60.0))
                                for d in (1.5, 1.0, 0.5, 0.0))
                    with bus.lock:
                        bus.tracks.append(Received(m.ConvoyTrackMsg(seq, t, pts), t))
                    clock.sleep_until(t + 0.5)
                    if clock.now() <= t:
                        stop.wait(0.01)

            threads = [threading.Thread(target=comp.run, args=(stop,), daemon=True),
                       threading.Thread(target=feeder, daemon=True)]
            for th in threads:
                th.start()
            t_start = clock.now()
            warm = min(120.0, 0.1 * sim_s)
            while clock.now() - t_start < warm and w.error is None:
                time.sleep(0.2)
            gc.collect()
            rss0, tick0 = _rss_mb(), comp.counters.ticks
            t_warm, wall0 = clock.now(), time.monotonic()
            samples = []
            while clock.now() - t_start < sim_s and w.error is None:
                time.sleep(1.0)
                samples.append((clock.now() - t_start, _rss_mb()))
            wall = time.monotonic() - wall0
            gc.collect()
            rss1 = _rss_mb()
            stop.set()
            for th in threads:
                th.join(timeout=5)
            w.stop()
            costs = list(comp.counters.tick_cost_s)
            ticks = comp.counters.ticks
            c = comp.counters
    lines = [json.loads(x) for x in log_path.read_text().splitlines()]
    numbers = [r["tick"] for r in lines]
    complete = numbers == list(range(1, len(numbers) + 1)) and len(numbers) == ticks
    sim_done = samples[-1][0] if samples else 0.0
    expected = sim_done / params.companion.tick_s
    states: dict[str, int] = {}
    for r in lines:
        states[r["state"]] = states.get(r["state"], 0) + 1
    misses = sum(1 for x in costs if x > TICK_DEADLINE_S)
    p50 = statistics.median(costs) * 1e3 if costs else math.nan
    p99 = float(np.percentile(costs, 99)) * 1e3 if costs else math.nan
    growth = 100.0 * (rss1 - rss0) / rss0
    return {
        "table": [
            ["simulated time", round(sim_done, 1), "s"],
            ["wall time after warm-up", round(wall, 1), "s"],
            ["pace after warm-up", round((sim_done - (t_warm - t_start)) / max(wall, 1e-9), 2),
             "x real time"],
            ["ticks (expected from sim time)", f"{ticks} ({expected:.0f})", ""],
            ["tick log complete (every tick, in order)", "yes" if complete else "NO", ""],
            ["RSS after warm-up / at end", f"{rss0:.1f} / {rss1:.1f}", "MB"],
            ["RSS growth", round(growth, 2), "%"],
            ["tick cost p50 / p99 (wall)", f"{p50:.2f} / {p99:.2f}", "ms"],
            ["deadline misses (cost > 0.5 s)", misses, ""],
            ["loop overruns / missed ticks (sim clock)", f"{c.overruns} / {c.missed_ticks}",
             ""],
            ["states (ticks)", json.dumps(states), ""],
            ["commands sent / refused", f"{c.commands} / {c.refused}", ""],
        ],
        "rss_samples": samples[:: max(1, len(samples) // 50)],
        "tick0_after_warmup": tick0,
    }
