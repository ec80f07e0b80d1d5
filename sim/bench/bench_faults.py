"""Faults, measured: the companion (LVFG guidance, real adapter, MavlinkLink over UDP)
flying the ArduPlane emulator at 8x real time THROUGH the lossy relay (sim/lossy_relay.py),
one phase per fault after the same engaged start, each against a parked convoy:

- clean link; 30 % loss each way; 300 ms latency + 150 ms jitter (reordering); all of
  these together; a 5 s outage (its phase includes the recovery).

Per phase: ticks commanded / ticks, ticks in each state, orbit-radius error median and p90
(|distance to the orbit centre - r_d| sampled every tick), and the relay's counts.

Run: ``.venv/bin/python -m sim.bench faults`` (``--quick``: shorter phases).
"""

from __future__ import annotations

import json
import math
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from companion.adapters import make_adapter
from companion.clock import ExternalClock
from companion.frames import GeoOrigin
from companion.loop import Companion
from companion.lvfg import Lvfg
from companion.mavlink_link import MavlinkLink, parse_connection
from companion.orbit_table import OrbitTable
from companion.params import load_default_params
from sim.autopilot.core import DEFAULT_HOME, VehicleConfig
from sim.bench.bench_soak import _Bus, _feed_tracks, _table
from sim.lossy_relay import LinkFaults, LossyRelay
from sim.world import World

PHASES = [
    ("clean", LinkFaults()),
    ("loss 30 %", LinkFaults(loss=0.3)),
    ("latency 300 ms + jitter 150 ms", LinkFaults(latency_s=0.3, jitter_s=0.15)),
    ("loss 30 % + 300 ms + jitter", LinkFaults(loss=0.3, latency_s=0.3, jitter_s=0.15)),
    ("outage 5 s (and recovery)", None),
]


def run(quick: bool) -> dict[str, Any]:
    phase_s = 30.0 if quick else 90.0
    params = load_default_params()
    origin = GeoOrigin(*DEFAULT_HOME)
    tmp = Path(tempfile.mkdtemp(prefix="faults-"))
    _table(tmp / "t.table", origin)
    cfg = VehicleConfig(personality="ardupilot", udp_port=0, tcp_port=-1, start="air",
                        start_alt_m=100.0, boot_delay_s=0.0)
    stop = threading.Event()
    results: list[dict[str, Any]] = []
    errs: list[tuple[float, float]] = []
    with World([cfg], speedup=8.0) as w, OrbitTable.load(tmp / "t.table") as orbits:
        sv = w.vehicles[0]
        assert sv.udp_port is not None
        relay = LossyRelay(("127.0.0.1", sv.udp_port), LinkFaults(), seed=1, now=lambda: w.t_s)
        clock = ExternalClock(wall_timeout_s=1.0)
        link = MavlinkLink(parse_connection(f"udpout:127.0.0.1:{relay.front_port}"),
                           clock=clock, origin=origin, on_time=clock.set,
                           use_telemetry_time=True, silence_clock=clock,
                           timeout_s=params.companion.mavlink_timeout_s)
        with relay, link:
            relay.start()
            link.start()
            w.start()
            t_wall = time.monotonic()
            while link.state() is None and time.monotonic() - t_wall < 30:
                time.sleep(0.05)
            st = link.state()
            assert st is not None, "no telemetry through the relay"
            convoy = (st.x_m + 80.0, st.y_m)
            bus = _Bus()

            def on_tick(_d: Any) -> None:
                s, o = link.state(), comp.last_orbit
                if s is not None and o is not None:
                    errs.append((clock.now(), abs(math.hypot(s.x_m - o.centre_x_m,
                                                             s.y_m - o.centre_y_m) - o.radius_m)))

            class _Log:
                def __init__(self) -> None:
                    self.rows: list[dict[str, Any]] = []

                def write(self, s: str) -> int:
                    self.rows.append(json.loads(s))
                    return len(s)

                def flush(self) -> None:
                    pass

            log = _Log()
            comp = Companion(params, uav_id="uav1", orbits=orbits, guidance=Lvfg(params),
                             fallback=Lvfg(params), link=link, clock=clock, bus=bus,
                             log_file=log,  # type: ignore[arg-type]
                             expect_pair=False, on_tick=on_tick,
                             make_adapter=lambda k: make_adapter(k, link, params, origin))

            threads = [threading.Thread(target=comp.run, args=(stop,), daemon=True),
                       threading.Thread(target=_feed_tracks, daemon=True,
                                        args=(bus, clock, stop, lambda _t: convoy, (1.0, 0.0)))]
            for th in threads:
                th.start()
            t0 = clock.now()
            while clock.now() - t0 < 60.0 and time.monotonic() - t_wall < 120:  # settle
                time.sleep(0.1)
            for name, faults in PHASES:
                if faults is None:
                    t_out = w.t_s + 1.0
                    relay.set_faults(LinkFaults(outage=(t_out, t_out + 5.0)))
                else:
                    relay.set_faults(faults)
                n0, e0, p0 = len(log.rows), len(errs), clock.now()
                lost0 = dict(relay.counts.lost)
                wall_end = time.monotonic() + phase_s + 60.0
                while clock.now() - p0 < phase_s and time.monotonic() < wall_end:
                    time.sleep(0.1)
                rows = log.rows[n0:]
                states: dict[str, int] = {}
                for r in rows:
                    states[r["state"]] = states.get(r["state"], 0) + 1
                e = np.array([x for _, x in errs[e0:]]) if len(errs) > e0 else np.array([np.nan])
                results.append({
                    "phase": name, "ticks": len(rows),
                    "commanded": sum(1 for r in rows if "sent" in r),
                    "states": states,
                    "orbit_err_p50_m": float(np.nanmedian(e)),
                    "orbit_err_p90_m": float(np.nanpercentile(e, 90)),
                    "lost": {k: relay.counts.lost[k] - lost0[k] for k in lost0},
                })
            stop.set()
            for th in threads:
                th.join(timeout=5)
            w.stop()
    table = [[r["phase"], f"{r['commanded']}/{r['ticks']} commanded, orbit err p50 "
              f"{r['orbit_err_p50_m']:.1f} m p90 {r['orbit_err_p90_m']:.1f} m, "
              f"states {json.dumps(r['states'])}", ""] for r in results]
    return {"table": table, "phases": results, "phase_s": phase_s}
