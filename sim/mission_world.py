"""The mission's simulator process: one :class:`sim.world.World` with every vehicle of the
mission, a ground-truth log, and a tiny control channel on stdin.

Run by :mod:`sim.mission` as ``python -m sim.mission_world SPEC.json``; not a user command.

- The spec (JSON, written by the orchestrator) names the vehicles (personality, system id,
  start position in the map's local frame, heading, height, wind) and the map origin.
- Every vehicle gets free-picked loopback ports (UDP ``udpin`` for its companion, TCP for
  the operator/recorder link); once the sockets are open the process prints one line
  ``READY {json}`` with the ports, then steps the world.
- Pacing: ``startup_speedup`` x real time until the orchestrator writes ``go K`` on stdin
  (K x real time, or ``max``); ``quit`` or end of stdin (the orchestrator is gone) stops the world cleanly.
- Ground truth: one JSON line per ``truth_period_s`` of simulator time with each vehicle's
  position (local ENU metres), course (from east, CCW), flight-path angle, airspeed, roll,
  mode and armed flag, straight from the flight dynamics model (not from telemetry).
"""

from __future__ import annotations

import json
import math
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

from companion.frames import GeoOrigin
from companion.zenoh_session import ZenohOptions
from sim.autopilot.core import VehicleConfig
from sim.fdm import Wind
from sim.world import World


def _configs(spec: dict[str, Any]) -> list[VehicleConfig]:
    home = tuple(float(v) for v in spec["home"])
    wind = Wind.parse(spec["wind"]) if spec.get("wind") else Wind()
    out = []
    for v in spec["vehicles"]:
        out.append(VehicleConfig(
            personality=v["personality"], instance=int(v["sysid"]) - 1, sysid=int(v["sysid"]),
            udp_port=0, tcp_port=0, home=(home[0], home[1], home[2]),
            boot_delay_s=float(spec.get("boot_delay_s", 0.0)), start="air",
            start_alt_m=float(v["height_m"]), start_heading_deg=float(v["heading_deg"]),
            start_airspeed_m_s=float(v.get("airspeed_m_s", 20.0)),
            start_offset_ne_m=(float(v["y_m"]), float(v["x_m"])), wind=wind,
            params={k: float(x) for k, x in v.get("params", {}).items()},
            seed=int(v["sysid"])))
    return out


def truth_record(world: World, origin: GeoOrigin) -> dict[str, Any]:
    rows = []
    for sv in world.vehicles:
        v = sv.vehicle
        st = v.state()
        e, n, u = (float(a) for a in origin.to_enu(st.lat_deg, st.lon_deg, st.alt_amsl_m))
        gs = st.groundspeed_m_s
        rows.append({
            "id": sv.sysid, "x": round(e, 3), "y": round(n, 3), "z": round(u, 3),
            "chi": round(math.atan2(st.v_north_m_s, st.v_east_m_s), 5),
            "gamma": round(math.atan2(-st.v_down_m_s, max(gs, 1e-6)), 5),
            "v": round(st.airspeed_m_s, 3), "gs": round(gs, 3), "roll": round(st.roll_rad, 4),
            "mode": v.p.mode_name(v.mode), "armed": bool(v.armed), "flying": bool(v.flying),
        })
    return {"t": round(world.t_s, 4), "v": rows}


class Control:
    """Reads ``go K`` / ``quit`` from stdin in a thread."""

    def __init__(self) -> None:
        self.speedup: float | None = None
        self.changed = threading.Event()
        self.quit = threading.Event()
        threading.Thread(target=self._read, name="mission-world-stdin", daemon=True).start()

    def _read(self) -> None:
        for line in sys.stdin:
            words = line.split()
            if not words:
                continue
            if words[0] == "quit":
                break
            if words[0] == "go" and len(words) == 2:
                try:
                    k = None if words[1] == "max" else float(words[1])
                except ValueError:
                    print(f"mission-world: bad control line {line.strip()!r}", flush=True)
                    continue
                self.speedup = k
                self.changed.set()
        self.quit.set()  # quit, or EOF: the orchestrator is gone


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print("usage: python -m sim.mission_world SPEC.json", file=sys.stderr)
        return 2
    spec = json.loads(Path(args[0]).read_text())
    origin = GeoOrigin(*[float(v) for v in spec["home"]])
    zopts = ZenohOptions(mode="client", connect=tuple(spec["zenoh_connect"]))
    truth_path = Path(spec["truth_log"])
    period = float(spec.get("truth_period_s", 0.1))
    until = float(spec.get("max_sim_s", 3600.0))
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    with World(_configs(spec), speedup=float(spec.get("startup_speedup", 1.0)),
               zenoh_options=zopts,
               mission=spec["mission"]) as world, truth_path.open("w") as truth:
        ports = [{"sysid": sv.sysid, "udp": sv.udp_port, "tcp": sv.tcp_port,
                  "personality": sv.vehicle.cfg.personality} for sv in world.vehicles]
        print("READY " + json.dumps({"vehicles": ports}), flush=True)
        ctl = Control()
        wall0 = time.monotonic()
        next_print = 10.0
        try:
            while not ctl.quit.is_set() and world.t_s < until:
                if ctl.changed.is_set():
                    ctl.changed.clear()
                    world.speedup = ctl.speedup
                    print(f"mission-world: pace {ctl.speedup or 'max'} x real time at "
                          f"t={world.t_s:.1f} s", flush=True)
                world.run_for(period)
                truth.write(json.dumps(truth_record(world, origin)) + "\n")
                if world.t_s >= next_print:
                    next_print += 10.0
                    truth.flush()
                    rate = world.t_s / max(time.monotonic() - wall0, 1e-6)
                    print(f"mission-world: t={world.t_s:.1f} s ({rate:.1f}x overall)",
                          flush=True)
        except KeyboardInterrupt:
            pass
        truth.flush()
        print(f"mission-world: stopped at t={world.t_s:.1f} s", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
