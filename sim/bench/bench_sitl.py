"""SITL speed: simulated seconds per wall-clock second of the JSBSim + emulator world.

Cases, all as fast as possible (``speedup=None``) with every vehicle's telemetry flowing
over real UDP sockets on 127.0.0.1:
- 1, 2 and 3 vehicles with a passive client per vehicle (it only listens);
- 2 vehicles with a companion-like client PROCESS per vehicle that follows the telemetry
  and, every 0.5 s of simulator time (the NMPC's 2 Hz), sends a heartbeat,
  GUIDED_CHANGE_SPEED and a SET_ATTITUDE_TARGET roll override, as the ArduPlane adapter
  does. It does no NMPC solve: this measures the simulator side, the companion's own cost
  is in the ``companion`` benchmark.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import statistics
import time
from typing import Any

from sim.autopilot.core import VehicleConfig
from sim.world import World


def _configs(n: int) -> list[VehicleConfig]:
    return [VehicleConfig(instance=i, udp_port=0, tcp_port=-1, start="air", boot_delay_s=0.0,
                          start_offset_ne_m=(0.0, 300.0 * i)) for i in range(n)]


def _passive(world: World) -> list[Any]:
    from pymavlink import mavutil

    out = []
    for sv in world.vehicles:
        c = mavutil.mavlink_connection(f"udpout:127.0.0.1:{sv.udp_port}", source_system=255,
                                       source_component=191)
        c.mav.heartbeat_send(18, 8, 0, 0, 0)
        out.append(c)
    return out


def _drain(clients: list[Any]) -> None:
    for c in clients:
        while c.recv_match(blocking=False) is not None:
            pass


def _companion_client(port: int, sysid: int, stop: Any) -> None:
    """A companion-like MAVLink client (separate process): 2 Hz commands in sim time."""
    from pymavlink import mavutil
    from pymavlink.dialects.v20 import ardupilotmega as mav

    c = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=sysid,
                                   source_component=191)
    c.mav.heartbeat_send(mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    next_t = 0.0
    k = 0
    while not stop.is_set():
        m = c.recv_match(blocking=True, timeout=0.05)
        if m is None or m.get_type() != "ATTITUDE":
            continue
        t = m.time_boot_ms / 1000.0
        if t < next_t:
            continue
        next_t = t + 0.5
        k += 1
        c.mav.heartbeat_send(mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        c.mav.command_int_send(sysid, 1, 0, mav.MAV_CMD_GUIDED_CHANGE_SPEED, 0, 0, 0,
                               18.0 + 4.0 * math.sin(k / 10.0), 0, 0, 0, 0, 0)
        r = math.radians(25.0 * math.sin(k / 7.0)) / 2.0
        c.mav.set_attitude_target_send(m.time_boot_ms, sysid, 1, 198,
                                       [math.cos(r), math.sin(r), 0.0, 0.0], 0, 0, 0, 0)
    c.close()


def _speed(n: int, sim_s: float, companion: bool) -> float:
    with World(_configs(n), speedup=None) as w:
        procs: list[Any] = []
        stop = mp.get_context("spawn").Event()
        clients: list[Any] = []
        if companion:
            ctx = mp.get_context("spawn")
            for sv in w.vehicles:
                p = ctx.Process(target=_companion_client, args=(sv.udp_port, sv.sysid, stop),
                                daemon=True)
                p.start()
                procs.append(p)
            time.sleep(1.0)  # let the clients start and say hello
        else:
            clients = _passive(w)
        w.run_for(1.0, paced=False)
        t0, s0 = time.perf_counter(), w.t_s
        while w.t_s < s0 + sim_s:
            w.run_for(0.5, paced=False)
            _drain(clients)
        wall = time.perf_counter() - t0
        stop.set()
        for p in procs:
            p.join(timeout=5.0)
            if p.is_alive():
                p.terminate()
        for c in clients:
            c.close()
        return (w.t_s - s0) / wall


def run(quick: bool) -> dict[str, Any]:
    reps = 1 if quick else 3
    sim_s = 15.0 if quick else 60.0
    rows: list[list[Any]] = []
    raw: dict[str, list[float]] = {}
    for n, comp in ((1, False), (2, False), (3, False), (2, True)):
        key = f"{n} vehicle{'s' if n > 1 else ''}" + (", companion-like clients" if comp else "")
        vals = [_speed(n, sim_s, comp) for _ in range(reps)]
        raw[key] = vals
        rows.append([f"sim s per wall s, {key} (as fast as possible)",
                     round(statistics.median(vals), 1), "x real time"])
    return {"table": rows, "raw": raw, "sim_s_per_run": sim_s, "repeats": reps}
