"""Soak: a long mission in faster-than-real-time SITL (two hours of simulator time; ten
minutes with --quick). One ArduPlane emulator (JSBSim) paced at ``SPEEDUP`` x real time,
the real companion loop (the NMPC with its generated C code by default, LVFG for the
approach and every fallback, as ``relay-companion run``; or LVFG alone), the real adapter,
MavlinkLink over UDP on 127.0.0.1, a real orbit table, on telemetry time, with a convoy
circling the table's middle.

Measured: resident memory after warm-up and at the end (growth %), ticks vs the number
expected from simulator time, the tick log (every tick number present, in order), the
companion's wall-clock cost per tick against the 0.5 s deadline (a miss = cost above
tick_s; nothing is injected, so any miss counts), the loop's own overrun/missed-tick
counters (on simulator time: at SPEEDUP x a wall hiccup of d s is d*SPEEDUP sim s), and,
for every missed tick, who was late: a monitor samples the world's simulator clock against
wall time, so a tick missed because the world thread stalled and then caught up (sim time
running faster than SPEEDUP for a moment) is told from one where the companion itself was
late (its tick cost, or waking late).

Run: ``.venv/bin/python -m sim.bench soak`` (or ``--quick``): NMPC at 10x. Options (this
module's own entry point): ``.venv/bin/python -m sim.bench.bench_soak --guidance lvfg
--speedup 20 [--quick] [--sim-s 600] [--out FILE.json]``.
"""

from __future__ import annotations

import argparse
import gc
import itertools
import json
import math
import resource
import shutil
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
from companion.guidance import Guidance
from companion.loop import Companion
from companion.lvfg import Lvfg
from companion.mavlink_link import MavlinkLink, parse_connection
from companion.nmpc import Nmpc
from companion.orbit_table import GridSpec, OrbitTable, write_table
from companion.params import Params, load_default_params
from companion.zenoh_link import Received
from sim.autopilot.core import DEFAULT_HOME, VehicleConfig
from sim.world import World

SPEEDUP = 10.0  # 2 h of simulator time in 12 min: what this shared 2-core box carries
GUIDANCE = ("nmpc", "lvfg")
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

    def no_fly_set(self) -> Any:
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


def _feed_tracks(bus: _Bus, clock: ExternalClock, stop: threading.Event,
                 convoy_at: Any, lags_s: tuple[float, ...]) -> None:
    """Push a convoy track (points at now - lag for each lag) every 0.5 s of ``clock``."""
    seq = 0
    while not stop.is_set():
        t = clock.now()
        seq += 1
        pts = tuple(m.TrackPoint(t - d, *convoy_at(t - d)) for d in lags_s)
        with bus.lock:
            bus.tracks.append(Received(m.ConvoyTrackMsg(seq, t, pts), t))
        clock.sleep_until(t + 0.5)
        if clock.now() <= t:
            stop.wait(0.01)


class _WorldPace:
    """Samples (wall, simulator time) of the world every ``period_s`` of wall time into arrays
    allocated (and touched) up front, so the monitor itself adds nothing to the RSS measured
    after the warm-up; it stops recording when they are full."""

    def __init__(self, world: World, wall_s: float, period_s: float = 0.005) -> None:
        self.world = world
        self.period_s = period_s
        cap = int(wall_s / period_s) + 1
        self._wall = np.full(cap, np.nan)
        self._sim = np.full(cap, np.nan)
        self.n = 0
        self._stop = threading.Event()
        self._th = threading.Thread(target=self._run, name="soak-pace", daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set() and self.n < len(self._wall):
            self._wall[self.n] = time.monotonic()
            self._sim[self.n] = self.world.t_s
            self.n += 1
            time.sleep(self.period_s)

    def start(self) -> None:
        self._th.start()

    def stop(self) -> None:
        self._stop.set()
        self._th.join(timeout=5)

    @property
    def full(self) -> bool:
        return self.n >= len(self._wall)

    def wall_at(self, t_sim: float) -> float:
        return float(np.interp(t_sim, self._sim[:self.n], self._wall[:self.n]))

    def around(self, t0_sim: float, t1_sim: float, margin_wall_s: float = 0.25,
               rate_wall_s: float = 0.05) -> dict[str, float]:
        """The world's pace from ``margin_wall_s`` of wall time before simulator time
        ``t0_sim`` to as much after ``t1_sim``: the longest wall gap with the sim clock
        standing still (a world stall) and the fastest sim/wall rate over ``rate_wall_s``
        (a catch-up burst)."""
        sim, wall = self._sim[:self.n], self._wall[:self.n]
        w0, w1 = self.wall_at(t0_sim) - margin_wall_s, self.wall_at(t1_sim) + margin_wall_s
        i0, i1 = np.searchsorted(wall, [w0, w1])
        s, w = sim[i0:i1], wall[i0:i1]
        if len(s) < 3:
            return {"world_stall_wall_ms": math.nan, "world_peak_rate_x": math.nan}
        still = np.diff(s) <= 0
        stall = 0.0
        run = 0.0
        for dw, st in zip(np.diff(w), still, strict=True):
            run = run + dw if st else 0.0
            stall = max(stall, run)
        j = np.searchsorted(w, w + rate_wall_s)
        ok = j < len(w)
        rate = (s[j[ok]] - s[ok]) / np.maximum(w[j[ok]] - w[ok], 1e-9) if ok.any() else [0.0]
        return {"world_stall_wall_ms": 1e3 * stall, "world_peak_rate_x": float(np.max(rate))}


class _GcPauses:
    """Wall start and length of every cyclic-GC collection of 5 ms or more (they hold the GIL:
    every thread of the process stops), in a bounded list."""

    def __init__(self, keep: int = 10_000) -> None:
        self.keep = keep
        self.pauses: list[tuple[float, float, int]] = []
        self._t0 = 0.0

    def __call__(self, phase: str, info: dict[str, Any]) -> None:
        if phase == "start":
            self._t0 = time.monotonic()
        elif (d := time.monotonic() - self._t0) >= 0.005 and len(self.pauses) < self.keep:
            self.pauses.append((self._t0, d, int(info.get("generation", -1))))

    def within(self, w0: float, w1: float) -> float:
        """The longest pause overlapping the wall window, in ms (0 if none)."""
        return 1e3 * max((d for t, d, _ in self.pauses if t < w1 and t + d > w0), default=0.0)


def _guidance(kind: str, params: Params) -> tuple[Guidance, str]:
    if kind == "nmpc":
        g = Nmpc(params)
        return g, f"NMPC ({g.solver_name}, {g.backend})"
    if kind == "lvfg":
        return Lvfg(params), "LVFG"
    raise ValueError(f"guidance {kind!r} must be one of {GUIDANCE}")


def _missed(lines: list[dict[str, Any]], tick_s: float, speedup: float,
            pace: _WorldPace, gcs: _GcPauses) -> list[dict[str, Any]]:
    """Every slot of the loop's tick grid with no tick in the log (a tick the loop skipped),
    with who was late. The grid: the loop ticks at its start time + k tick_s (a late tick
    still sits in its slot), so the phase is the typical ``t mod tick_s``."""
    if len(lines) < 2:
        return []
    phase = float(np.median([r["t"] % tick_s for r in lines]))

    def slot(t: float) -> int:
        return math.floor((t - phase) / tick_s + 1e-6)

    out = []
    for a, b in itertools.pairwise(lines):
        missed = slot(b["t"]) - slot(a["t"]) - 1
        if missed <= 0:
            continue
        cost_ms = float(a.get("cost_ms") or 0.0)
        w = pace.around(a["t"], b["t"])
        w0, w1 = pace.wall_at(a["t"]), pace.wall_at(b["t"])
        gc_ms = gcs.within(w0, w1)
        busy = cost_ms * 1e-3 * speedup >= 0.5 * tick_s  # the tick took half a period or more
        if gc_ms >= 10.0:
            who = "GC pause (every thread stops)"
        elif busy and w["world_stall_wall_ms"] >= 20.0:
            who = "process stalled (world and companion at once: the shared box)"
        elif busy:
            who = "companion (tick cost)"
        elif w["world_peak_rate_x"] > 1.5 * speedup:
            who = "world (stall, then catch-up)"
        else:
            who = "companion (woke late)"
        out.append({"t_s": a["t"], "next_t_s": b["t"], "missed": missed,
                    "tick_cost_ms": cost_ms, "tick_elapsed_sim_s": float(a["elapsed_s"]),
                    "solve_ms": a.get("solve_ms"), "gc_ms": round(gc_ms, 1),
                    **{k: round(v, 1) for k, v in w.items()}, "who": who})
    return out


def run(quick: bool, *, guidance: str = "nmpc", speedup: float = SPEEDUP,
        sim_s: float | None = None) -> dict[str, Any]:
    sim_s = sim_s if sim_s is not None else (600.0 if quick else 7200.0)
    params = load_default_params()
    origin = GeoOrigin(*DEFAULT_HOME)
    tmp = Path(tempfile.mkdtemp(prefix="soak-"))
    _table(tmp / "soak.table", origin)
    log_path = tmp / "ticks.jsonl"
    cfg = VehicleConfig(personality="ardupilot", udp_port=0, tcp_port=-1, start="air",
                        start_alt_m=100.0, boot_delay_s=0.0,
                        params={"ROLL_LIMIT_DEG": params.envelope.bank_max_deg + 5.0})
    stop = threading.Event()
    costs: list[float] = []
    law, law_name = _guidance(guidance, params)
    with World([cfg], speedup=speedup) as w, OrbitTable.load(tmp / "soak.table") as orbits, \
            log_path.open("w") as log_file:
        sv = w.vehicles[0]
        clock = ExternalClock(wall_timeout_s=1.0)
        link = MavlinkLink(parse_connection(f"udpout:127.0.0.1:{sv.udp_port}"), clock=clock,
                           origin=origin, on_time=clock.set, use_telemetry_time=True,
                           timeout_s=params.companion.mavlink_timeout_s)
        pace = _WorldPace(w, wall_s=120.0 + 1.5 * sim_s / speedup)
        gcs = _GcPauses()
        gc.callbacks.append(gcs)
        with link:
            link.start()
            w.start()
            pace.start()
            t_wall = time.monotonic()
            while link.state() is None and time.monotonic() - t_wall < 30:
                time.sleep(0.05)
            bus = _Bus()
            comp = Companion(params, uav_id="uav1", orbits=orbits, guidance=law,
                             fallback=Lvfg(params), link=link, clock=clock, bus=bus,
                             log_file=log_file, expect_pair=False, cost_timer=time.perf_counter,
                             make_adapter=lambda k: make_adapter(k, link, params, origin))

            def circling(t: float) -> tuple[float, float]:  # 5 m/s on a 300 m circle
                return 300.0 * math.cos(t / 60.0), 300.0 * math.sin(t / 60.0)

            threads = [threading.Thread(target=comp.run, args=(stop,), daemon=True),
                       threading.Thread(target=_feed_tracks, daemon=True,
                                        args=(bus, clock, stop, circling,
                                              (1.5, 1.0, 0.5, 0.0)))]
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
            pace.stop()
            gc.callbacks.remove(gcs)
            w.stop()
            costs = list(comp.counters.tick_cost_s)
            ticks = comp.counters.ticks
            c = comp.counters
    lines = [json.loads(x) for x in log_path.read_text().splitlines()]
    shutil.rmtree(tmp, ignore_errors=True)  # the table and the tick log (read above)
    numbers = [r["tick"] for r in lines]
    complete = numbers == list(range(1, len(numbers) + 1)) and len(numbers) == ticks
    sim_done = samples[-1][0] if samples else 0.0
    expected = sim_done / params.companion.tick_s
    states: dict[str, int] = {}
    laws: dict[str, int] = {}
    for r in lines:
        states[r["state"]] = states.get(r["state"], 0) + 1
        if "guidance" in r:
            laws[r["guidance"]] = laws.get(r["guidance"], 0) + 1
    solve = [r["solve_ms"] for r in lines if r.get("guidance") in ("ok", "suboptimal")]
    r_d = params.orbit.r_d_m
    orb_err = [abs(math.hypot(r["uav"][0] - r["orbit0"][0], r["uav"][1] - r["orbit0"][1]) - r_d)
               for r in lines if r["state"] == "engaged" and "uav" in r and "orbit0" in r]
    err_txt = (f"{statistics.median(orb_err):.1f} / {float(np.percentile(orb_err, 90)):.1f}"
               if orb_err else "n/a")
    misses = sum(1 for x in costs if x > TICK_DEADLINE_S)
    p50 = statistics.median(costs) * 1e3 if costs else math.nan
    p99 = float(np.percentile(costs, 99)) * 1e3 if costs else math.nan
    cmax = max(costs) * 1e3 if costs else math.nan
    growth = 100.0 * (rss1 - rss0) / rss0
    gaps = _missed(lines, params.companion.tick_s, speedup, pace, gcs)
    who: dict[str, int] = {}
    for g in gaps:
        who[g["who"]] = who.get(g["who"], 0) + g["missed"]
    solve_txt = (f"{statistics.median(solve):.2f} / {float(np.percentile(solve, 99)):.2f}"
                 if solve else "n/a")
    return {
        "table": [
            ["guidance / speedup", f"{law_name} / {speedup:g}x", ""],
            ["simulated time", round(sim_done, 1), "s"],
            ["wall time after warm-up", round(wall, 1), "s"],
            ["pace after warm-up", round((sim_done - (t_warm - t_start)) / max(wall, 1e-9), 2),
             "x real time"],
            ["ticks (expected from sim time)", f"{ticks} ({expected:.0f})", ""],
            ["tick log complete (every tick, in order)", "yes" if complete else "NO", ""],
            ["RSS after warm-up / at end", f"{rss0:.1f} / {rss1:.1f}", "MB"],
            ["RSS growth", round(growth, 2), "%"],
            ["tick cost p50 / p99 / max (wall)", f"{p50:.2f} / {p99:.2f} / {cmax:.1f}", "ms"],
            [f"{guidance.upper()} step p50 / p99 (wall, in the tick)", solve_txt, "ms"],
            ["orbit error p50 / p90 (engaged ticks, moving convoy)", err_txt, "m"],
            ["deadline misses (cost > 0.5 s)", misses, ""],
            ["loop overruns / missed ticks (sim clock)", f"{c.overruns} / {c.missed_ticks}",
             ""],
            ["missed ticks by cause (from the tick log's grid)", json.dumps(who) if who else
             "none", ""],
            ["GC pauses >= 5 ms / longest", f"{len(gcs.pauses)} / "
             f"{max((d for _, d, _ in gcs.pauses), default=0.0) * 1e3:.1f}", "ms"],
            ["states (ticks)", json.dumps(states), ""],
            ["guidance (commanded ticks)", json.dumps(laws), ""],
            ["commands sent / refused", f"{c.commands} / {c.refused}", ""],
        ],
        "missed_detail": gaps,
        "pace_monitor_full": pace.full,
        "rss_samples": samples[:: max(1, len(samples) // 50)],
        "tick0_after_warmup": tick0,
        "guidance": guidance,
        "speedup": speedup,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sim.bench.bench_soak",
                                 description="the soak with a choice of guidance and pace")
    ap.add_argument("--guidance", choices=GUIDANCE, default="nmpc")
    ap.add_argument("--speedup", type=float, default=SPEEDUP,
                    help=f"simulator pace, x real time (default {SPEEDUP:g})")
    ap.add_argument("--quick", action="store_true", help="ten minutes of simulator time")
    ap.add_argument("--sim-s", type=float, default=None, help="simulator seconds (overrides)")
    ap.add_argument("--out", default=None, help="also write the result as JSON here")
    args = ap.parse_args(argv)
    if not (args.speedup > 0 and math.isfinite(args.speedup)):
        ap.error("--speedup must be a positive number")
    if args.sim_s is not None and not args.sim_s > 0:
        ap.error("--sim-s must be positive")
    res = run(args.quick, guidance=args.guidance, speedup=args.speedup, sim_s=args.sim_s)
    for row in res["table"]:
        print("  ".join(str(v) for v in row), flush=True)
    for g in res["missed_detail"]:
        print("missed:", json.dumps(g))
    if args.out:
        Path(args.out).write_text(json.dumps(res, indent=2, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
