"""The whole mission in SITL: every part a separate OS process over real loopback sockets.

:func:`run_mission` starts, in order,

1. a Zenoh router in this process on a free ``tcp/127.0.0.1`` port (every child is a Zenoh
   client of it; nothing else listens);
2. ``relay-gcs relay-point`` (where the intermediate relay UAV loiters; published on Zenoh);
3. the simulator world (:mod:`sim.mission_world`): two following UAVs on the case's first
   desired orbit, 180 degrees apart, and the relay UAV, JSBSim + autopilot emulator, real
   time until everyone is ready;
4. an operator link per vehicle (MAVLink TCP: .tlog recorder, GUIDED/OFFBOARD, DO_REPOSITION);
5. one ``relay-companion run`` per following UAV (MAVLink UDP, telemetry clock);
6. ``relay-gcs monitor`` (its address is printed);
7. ``relay-gcs convoy --case CASE --time sim`` with route time 0 a few simulator seconds
   ahead, so the UAVs settle on the first orbit first;

then switches the world to ``speedup`` x real time, prints progress (simulator time, each
UAV's companion state, orbit error, out-of-communication samples so far from ground truth)
and, at the end of the case, stops every child (SIGINT, SIGTERM, SIGKILL, in that order;
also on Ctrl-C or a failure) and hands the logs to :mod:`sim.report`. ``MissionConfig.faults``
kills and restarts children mid-mission (:mod:`sim.mission_faults`).
"""

from __future__ import annotations

import contextlib
import json
import math
import re
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, cast

import numpy as np

from companion import messages as m
from companion.frames import course_to_heading_deg
from companion.params import Params, load_params
from sim.mission_faults import FaultError, FaultRunner, KillRestart, check_schedule, parse_fault
from sim.mission_link import OperatorLink
from sim.mission_procs import Children, MissionError, free_port, log_match, script, wait_for
from sim.mission_truth import TruthTail
from sim.mission_zones import ZoneSchedule
from sim.mission_zones import check_schedule as check_zone_schedule

FOLLOWERS = (("uav1", 1), ("uav2", 2))
RELAY = ("relay", 3)


@dataclass(frozen=True, slots=True)
class MissionConfig:
    case: str = "case1"
    guidance: str = "nmpc"
    personality: str = "ardupilot"
    table_path: Path = Path("build/tables/default.tbl")
    out_dir: Path = Path("build/missions/case1")
    params_path: Path | None = None
    wind: str | None = None  # sim.fdm.Wind.parse text, e.g. "5,270,light"
    speedup: float | None = 4.0  # x real time once running; None: as fast as possible
    duration_s: float | None = None  # mission seconds after route time 0 (default: the route's)
    lead_s: float = 15.0  # simulator s from the convoy publisher's start to route t=0
    gcs_xyz: tuple[float, float, float] = (20.0, 30.0, 10.0)
    relay: bool = True
    monitor: bool = True
    monitor_port: int = 0  # 0: free-picked
    progress: bool = True
    extra_companion_args: tuple[str, ...] = ()
    startup_timeout_s: float = 90.0
    overrides: tuple[str, ...] = ()  # SECTION.KEY=VALUE (sim.mission_params)
    monitor_shot: Path | None = None  # PNG of the operator monitor taken mid-mission
    shot_at_s: float | None = None  # mission time of the picture (default: 60% through)
    # the world's pace until every process is up: slow, so that the few wall seconds the
    # processes take to start cost little simulator time
    startup_speedup: float = 0.5  # (the companions tick on wall time below ~0.3x)
    faults: tuple[KillRestart, ...] = ()  # processes killed and restarted (sim.mission_faults)
    no_fly_path: Path | None = None  # a no-fly zone file for the companions (--no-fly)
    # how the zones reach the companions: "file" (their --no-fly) or "gcs" (relay-gcs no-fly
    # publishes the file, the companions run with --gcs-no-fly, the monitor draws what it gets)
    no_fly_via: str = "file"
    # with no_fly_via "gcs": (route s, zone file) -- the GCS's file becomes that file then
    no_fly_at: tuple[tuple[float, str], ...] = ()


@dataclass(slots=True)
class MissionRun:
    """What a finished mission leaves behind for the report."""

    config: MissionConfig
    params: Params
    t0_sim_s: float
    duration_s: float
    truth: TruthTail
    logs: dict[str, Path] = field(default_factory=dict)
    tlogs: dict[str, Path] = field(default_factory=dict)
    monitor_url: str = ""
    relay_point: dict[str, Any] | None = None
    relay_moves: int = 0  # points the relay UAV was sent to (the first, then each move)
    # (route s, logs/FILE): the GCS zone files in force from then on (--no-fly-via gcs)
    zone_schedule: list[tuple[float, str]] = field(default_factory=list)
    statuses: dict[str, dict[str, Any]] = field(default_factory=dict)
    wall_s: float = 0.0
    sim_rate: float = 0.0
    summaries: dict[str, dict[str, Any]] = field(default_factory=dict)
    faults: dict[str, Any] = field(default_factory=dict)  # FaultRunner.record()


class RelayPointFile:
    """``relay-gcs relay-point --out``: the point it computed, and each one it moved to for a
    GCS zone set (the file is replaced whole). ``poll`` returns a point once, when it is new."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._seen: tuple[float, float, float, float] | None = None
        self._stamp: tuple[int, int] | None = None

    def poll(self) -> dict[str, Any] | None:
        try:
            st = self.path.stat()
            if (st.st_mtime_ns, st.st_size) == self._stamp:
                return None
            self._stamp = (st.st_mtime_ns, st.st_size)
            rp = json.loads(self.path.read_text())["relay_point"]
            key = (float(rp["x_m"]), float(rp["y_m"]), float(rp["height_m"]), float(rp["radius_m"]))
        except (OSError, ValueError, KeyError, TypeError):
            return None  # not written yet, or a bad file: the relay UAV stays where it is
        if not all(math.isfinite(v) for v in key) or key == self._seen:
            return None
        self._seen = key
        return cast(dict[str, Any], rp)


class Hub:
    """The Zenoh router all children connect to, plus what this process listens to."""

    def __init__(self, mission: str) -> None:
        import zenoh

        from companion.zenoh_session import ZenohOptions, build_config

        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        conf = build_config(ZenohOptions(listen=(self.endpoint,)))
        conf.insert_json5("mode", '"router"')
        self.session: Any = zenoh.open(conf)
        self.sim_t = -1.0
        self.status: dict[str, dict[str, Any]] = {}
        self.tracks = 0
        self.bad = 0
        self._lock = threading.Lock()
        self._subs: list[Any] = [
            self.session.declare_subscriber(m.key_sim_clock(mission), self._on_clock),
            self.session.declare_subscriber(m.key_all_status(mission), self._on_status),
            self.session.declare_subscriber(m.key_track(mission), self._on_track),
        ]

    def _on_clock(self, sample: Any) -> None:
        try:
            self.sim_t = m.decode_sim_clock(sample.payload.to_bytes())
        except m.PayloadError:
            self.bad += 1

    def _on_status(self, sample: Any) -> None:
        try:
            st = m.decode_status(sample.payload.to_bytes())
        except m.PayloadError:
            self.bad += 1
            return
        with self._lock:
            self.status[st.uav_id] = {
                "state": st.state, "reason": st.reason, "mode": st.mode,
                "autopilot": st.autopilot, "position_m": st.position_m, "orbit": st.orbit,
                "in_area": st.in_area, "solve_ms": st.solve_ms, "stamp_s": st.stamp_s,
                "counters": dict(st.counters)}

    def _on_track(self, sample: Any) -> None:
        self.tracks += 1

    def publish_relay(self, mission: str, seq: int, rec: dict[str, Any] | None,
                      relay_point: dict[str, Any] | None) -> None:
        """The relay UAV has no companion: publish its status from the world's ground truth
        (what its telemetry bridge would), so the monitor draws it and uses it in the chain."""
        row = next((r for r in (rec or {}).get("v", []) if r["id"] == RELAY[1]), None)
        if row is None:
            return
        orbit = None if relay_point is None else (
            float(relay_point["x_m"]), float(relay_point["y_m"]), float(relay_point["height_m"]),
            float(relay_point["radius_m"]))
        msg = m.StatusMsg(uav_id=RELAY[0], seq=seq, stamp_s=float(rec["t"]),  # type: ignore[index]
                          state="released", reason="intermediate relay: autopilot loiter, no "
                          "companion", autopilot="sim", mode=str(row["mode"]),
                          position_m=(float(row["x"]), float(row["y"]), float(row["z"])),
                          course_rad=float(row["chi"]), orbit=orbit)
        with contextlib.suppress(Exception):
            self.session.put(m.key_status(mission, RELAY[0]), m.encode_status(msg))

    def status_of(self, uav_id: str) -> dict[str, Any] | None:
        with self._lock:
            s = self.status.get(uav_id)
            return dict(s) if s else None

    def close(self) -> None:
        for s in self._subs:
            with contextlib.suppress(Exception):
                s.undeclare()
        with contextlib.suppress(Exception):
            self.session.close()


def is_route_file(case: str) -> bool:
    return case.lower().endswith((".csv", ".geojson", ".json"))


def load_case_route(case: str) -> Any:
    """A built-in case (``case1``) or a route file (CSV/GeoJSON) as a gcs_bridge Route."""
    from gcs_bridge.routes import RouteError, builtin_route, load_route

    try:
        return load_route(case) if is_route_file(case) else builtin_route(case)
    except RouteError as exc:
        raise MissionError(str(exc)) from None


def route_args(case: str) -> list[str]:
    return ["--route", case] if is_route_file(case) else ["--case", case]


def _say(cfg: MissionConfig, text: str) -> None:
    if cfg.progress:
        print(text, flush=True)


def initial_layout(table: Any, route: Any, params: Params) -> list[dict[str, Any]]:
    """Following UAVs on the first desired orbit, 180 degrees apart, flying it CCW."""
    lk = table.lookup(np.asarray(route.position_at(0.0), dtype=float).reshape(1, 2))
    if not bool(lk.valid[0]):
        raise MissionError(f"the orbit table has no valid orbit at route {route.name}'s start "
                           f"{np.round(route.position_at(0.0), 1).tolist()}: rebuild it for "
                           "this map/area")
    cx, cy = (float(v) for v in lk.centre_xy_m[0])
    h = float(lk.height_m[0])
    r = params.orbit.r_d_m
    out = []
    for k, (name, sysid) in enumerate(FOLLOWERS):
        ph = math.pi * k
        out.append({"name": name, "sysid": sysid, "cx_m": cx, "cy_m": cy,
                    "x_m": cx + r * math.cos(ph),
                    "y_m": cy + r * math.sin(ph), "height_m": h,
                    "heading_deg": course_to_heading_deg(ph + math.pi / 2)})
    return out


def _progress_line(hub: Hub, truth: TruthTail, t0: float, dur: float,
                   wall0: float, sim0: float) -> str:
    t_sim = max(hub.sim_t, 0.0)
    rate = (t_sim - sim0) / max(time.monotonic() - wall0, 1e-6)
    parts = [f"t={t_sim - t0:6.1f}/{dur:.0f} s (sim {t_sim:6.1f} s, {rate:.1f}x)"]
    for name, _ in FOLLOWERS:
        st = hub.status_of(name)
        if st is None:
            parts.append(f"{name}: -")
            continue
        err = ""
        if st["orbit"] and st["position_m"]:
            o, p = st["orbit"], st["position_m"]
            err = (f" d={abs(math.hypot(p[0] - o[0], p[1] - o[1]) - o[3]):4.1f}m"
                   f" dh={p[2] - o[2]:+5.1f}m")
        parts.append(f"{name}: {st['state']}/{st['mode']}{err}")
    per, both = truth.out_counts()
    parts.append(f"out-of-comm {'/'.join(map(str, per))} ({both})")
    return "  ".join(parts)


def _start_shot(cfg: MissionConfig, url: str) -> Any:
    """The monitor picture, in a thread; False (and a note) when it cannot be taken."""
    from sim.mission_shot import ShotThread, available

    why = available()
    if why is not None:
        _say(cfg, f"no monitor picture: {why}")
        return False
    assert cfg.monitor_shot is not None
    return ShotThread(url, cfg.monitor_shot)


def run_mission(cfg: MissionConfig, on_ready: Callable[[MissionRun], None] | None = None
                ) -> MissionRun:
    """Fly one case; returns the run for :func:`sim.report.write_report`. Raises MissionError."""
    from companion.orbit_table import OrbitTable, TableError
    from companion.params import default_params_path
    from gcs_bridge.urban import load_default_map

    wall0 = time.monotonic()
    params_path = cfg.params_path or default_params_path()
    if cfg.overrides:
        from sim.mission_params import apply_overrides

        cfg.out_dir.mkdir(parents=True, exist_ok=True)
        try:
            params_path = apply_overrides(params_path, cfg.overrides, cfg.out_dir / "params.toml")
        except ValueError as exc:
            raise MissionError(str(exc)) from None
    params = load_params(params_path)
    umap = load_default_map()
    route = load_case_route(cfg.case)
    dur = float(cfg.duration_s if cfg.duration_s is not None else route.duration_s)
    try:
        check_schedule(cfg.faults, dur)
    except FaultError as exc:
        raise MissionError(str(exc)) from None
    if umap.origin is None:
        raise MissionError("the default map has no WGS84 origin; the vehicles need one")
    try:
        table = OrbitTable.load(cfg.table_path, expected_map_hash=umap.map_hash)
    except TableError as exc:
        raise MissionError(str(exc)) from None
    try:
        layout = initial_layout(table, route, params)
    finally:
        table.close()
    out = cfg.out_dir
    logs_dir, tlog_dir = out / "logs", out / "tlogs"
    for d in (logs_dir, tlog_dir):
        d.mkdir(parents=True, exist_ok=True)
    origin = umap.origin
    zone_args: list[str] = []
    if cfg.no_fly_path is not None:
        from companion.no_fly import NoFlyError, check_guidance, load_no_fly

        try:
            check_guidance(load_no_fly(cfg.no_fly_path, origin), cfg.guidance)
        except NoFlyError as exc:
            raise MissionError(f"--no-fly {exc}") from None
        kept = logs_dir / "no_fly.toml"  # the report reads the zones from here
        kept.write_bytes(cfg.no_fly_path.read_bytes())
        zone_args = ["--no-fly", str(kept)]
    via_gcs = cfg.no_fly_path is not None and cfg.no_fly_via == "gcs"
    if cfg.no_fly_at and not via_gcs:
        raise MissionError("--no-fly-at needs --no-fly FILE --no-fly-via gcs (the zones change "
                           "at the GCS)")
    try:
        check_zone_schedule(cfg.no_fly_at, origin, dur)
    except ValueError as exc:
        raise MissionError(str(exc)) from None
    zone_plan = (ZoneSchedule.start(logs_dir, cast(Path, cfg.no_fly_path), cfg.no_fly_at)
                 if via_gcs else None)
    companion_zones = ["--gcs-no-fly"] if via_gcs else zone_args
    mission = params.mission.name
    gx, gy, gz = cfg.gcs_xyz
    zc = ["--zenoh-mode", "client", "--connect"]
    relay_json = out / "relay_point.json"
    relay_file = RelayPointFile(relay_json)
    truth_path = logs_dir / "truth.jsonl"
    truth = TruthTail(truth_path, route, umap, params.feasible.r_com_max_m,
                      params.feasible.convoy_antenna_height_m, params.nmpc.ts_s,
                      tuple(s for _, s in FOLLOWERS))
    truth.end_s = dur
    run = MissionRun(cfg, params, 0.0, dur, truth)
    hub = Hub(mission)
    links: list[OperatorLink] = []
    try:
        with Children(logs_dir) as kids:
            zc.append(hub.endpoint)
            # 2. relay point (computed while the rest starts)
            rp_child = None
            if cfg.relay:
                rp_child = kids.start("relay-point", [
                    *script("relay-gcs"), "relay-point", "--gcs", f"{gx},{gy},{gz}",
                    *route_args(cfg.case), "--params", str(params_path), "--no-chain",
                    "--out", str(relay_json), "--publish",
                    *(["--gcs-no-fly"] if via_gcs else zone_args), *zc], critical=False)
            # 3. the world
            # the following UAVs are set up as `relay-companion preflight` demands of a real
            # autopilot: a bank limit above the envelope's (ArduPlane's default is 45 deg)
            setup = ({"ROLL_LIMIT_DEG": params.envelope.bank_max_deg + 5.0}
                     if cfg.personality == "ardupilot" else {})
            vehicles = [{**v, "personality": cfg.personality, "params": setup} for v in layout]
            if cfg.relay:
                vehicles.append({"name": RELAY[0], "sysid": RELAY[1],
                                 "personality": cfg.personality, "x_m": gx, "y_m": gy,
                                 "height_m": 80.0, "heading_deg": 0.0})
            spec = {"home": [origin.lat_deg, origin.lon_deg, origin.alt_m],
                    "startup_speedup": cfg.startup_speedup,
                    "vehicles": vehicles, "wind": cfg.wind, "mission": mission,
                    "zenoh_connect": [hub.endpoint], "truth_log": str(truth_path),
                    "max_sim_s": 4 * (dur + 120.0) + 600.0}
            spec_path = logs_dir / "world_spec.json"
            spec_path.write_text(json.dumps(spec, indent=1))
            world = kids.start("world", [sys.executable, "-m", "sim.mission_world",
                                         str(spec_path)], stdin=True)
            ready = cast("re.Match[str]", wait_for(
                lambda: log_match(world, r"^READY (.*)$"), cfg.startup_timeout_s,
                "the simulator world to open its sockets", kids))
            ports = {v["sysid"]: v for v in json.loads(ready.group(1))["vehicles"]}
            names = {v["sysid"]: v["name"] for v in vehicles}
            _say(cfg, f"world up: {len(ports)} vehicles ({cfg.personality}); Zenoh router "
                      f"{hub.endpoint}")
            # 4. operator links (.tlog recorders)
            for sysid, pv in ports.items():
                tl = tlog_dir / f"{names[sysid]}-operator.tlog"
                link = OperatorLink(names[sysid], int(pv["tcp"]), sysid, tl)
                links.append(link)
                kids.before_stop(link.close)  # before the world closes their sockets
                link.start()
                run.tlogs[f"{names[sysid]}-operator"] = tl
            # the operator parks the followers on the first orbit, counter-clockwise, until
            # their companions take over
            for v in layout:
                lk = next(x for x in links if x.sysid == v["sysid"])
                lk.reposition(origin, v["cx_m"], v["cy_m"], v["height_m"], params.orbit.r_d_m,
                              ccw=True)
            # 5. convoy, route time 0 at t0 (simulator seconds; before t0 the convoy
            # stands at the route's start and the UAVs settle on its orbit)
            t0 = math.ceil((hub.sim_t + cfg.lead_s) * 10.0) / 10.0
            run.t0_sim_s = t0
            truth.t0_s = t0
            kids.start("convoy", [*script("relay-gcs"), "convoy", *route_args(cfg.case),
                                  "--time", "sim", "--start-s", f"{t0:.3f}", "--params",
                                  str(params_path), "--hold", *zc])
            if zone_plan is not None:  # the operator's zone file, published by the GCS
                kids.start("no-fly", [*script("relay-gcs"), "no-fly", str(zone_plan.published),
                                      "--params", str(params_path), "--quiet", *zc])
            # 6. companions
            for (name, sysid), (pair, _) in zip(FOLLOWERS, reversed(FOLLOWERS)):
                log = logs_dir / f"{name}-ticks.jsonl"
                tl = tlog_dir / f"{name}-companion.tlog"
                run.logs[name] = log
                run.tlogs[f"{name}-companion"] = tl
                kids.start(f"companion-{name}", [
                    *script("relay-companion"), "run", "--params", str(params_path),
                    "--table", str(cfg.table_path), "--expected-map-hash", umap.map_hash,
                    "--mavlink", f"udpout:127.0.0.1:{ports[sysid]['udp']}",
                    "--target-system", str(sysid), "--uav-id", name, "--pair-id", pair,
                    "--clock", "telemetry", "--guidance", cfg.guidance,
                    "--origin", f"{origin.lat_deg},{origin.lon_deg},{origin.alt_m}",
                    "--log", str(log), "--tlog", str(tl), "--wait-autopilot", "60",
                    *companion_zones, *cfg.extra_companion_args, *zc])
            # 7. monitor
            if cfg.monitor:
                mport = cfg.monitor_port or free_port()
                mon = kids.start("monitor", [
                    *script("relay-gcs"), "monitor", "--port", str(mport), "--params",
                    str(params_path), "--gcs", f"{gx},{gy},{gz}",
                    *([] if via_gcs else zone_args), *zc],
                    critical=False)
                got = wait_for(lambda: log_match(mon, r"on (http://\S+)") or not mon.alive(),
                               cfg.startup_timeout_s, "the operator monitor", kids)
                if isinstance(got, re.Match):
                    run.monitor_url = got.group(1)
                    _say(cfg, f"operator monitor: {run.monitor_url}")
                else:
                    _say(cfg, f"operator monitor failed to start (see {mon.log_path})")
            # companions up and talking (their status on Zenoh)
            wait_for(lambda: all(hub.status_of(n) for n, _ in FOLLOWERS),
                     cfg.startup_timeout_s, "both companions' status on Zenoh", kids)
            _say(cfg, "companions up: " + ", ".join(
                f"{n} {hub.status_of(n)['state']}" for n, _ in FOLLOWERS))  # type: ignore[index]
            wait_for(lambda: hub.tracks > 0, cfg.startup_timeout_s, "the convoy track", kids)

            def have_track() -> bool:
                return all("no convoy track" not in (hub.status_of(n) or {}).get(
                    "reason", "no convoy track") for n, _ in FOLLOWERS)

            # (before the hand-over: a PX4 companion in OFFBOARD without a track would only
            # hold a position setpoint and the UAV would wander off the orbit)
            wait_for(have_track, cfg.startup_timeout_s, "the companions to get the track", kids)
            if via_gcs:
                wait_for(lambda: all((hub.status_of(n) or {}).get("counters", {}).get(
                    "zones_gcs_seq", 0) >= 1 for n, _ in FOLLOWERS), cfg.startup_timeout_s,
                    "the companions to fly the GCS's zone set", kids)
                _say(cfg, "companions fly the GCS's zone set (relay-gcs no-fly)")
            # the operator hands the followers to their companions (PX4: OFFBOARD)
            by_name = {lk.name: lk for lk in links}

            def handed() -> bool:
                done = True
                for n, _ in FOLLOWERS:
                    lk = by_name[n]
                    if not lk.in_companion_mode():
                        lk.request_companion_mode()
                        done = False
                return done

            wait_for(handed, 30.0, "the followers to enter GUIDED/OFFBOARD", kids, 0.5)
            pace = "max" if cfg.speedup is None else f"{cfg.speedup:g}"
            kids.send(world, f"go {pace}")
            _say(cfg, f"convoy {cfg.case} starts at sim t={t0:.1f} s; running {dur:.0f} s at "
                      f"{pace} x real time ({cfg.guidance}, {cfg.personality})")
            faults = FaultRunner(cfg.faults, kids, hub, t0, pace, lambda s: kids.send(world, s),
                                 lambda s: _say(cfg, s), tuple(n for n, _ in FOLLOWERS))
            if on_ready is not None:
                on_ready(run)
            wall_run0 = time.monotonic()
            sim_run0 = hub.sim_t
            last_print = last_relay = 0.0
            relay_seq = 0
            shot: Any = None
            shot_at = t0 + (cfg.shot_at_s if cfg.shot_at_s is not None else 0.6 * dur)
            while hub.sim_t < t0 + dur + 0.5:
                faults.poll(hub.sim_t)
                kids.check()
                truth.poll()
                if (cfg.monitor_shot is not None and shot is None and run.monitor_url
                        and hub.sim_t >= shot_at):
                    shot = _start_shot(cfg, run.monitor_url)
                if zone_plan is not None:
                    for line in zone_plan.poll(hub.sim_t - t0):
                        _say(cfg, line)
                rp = relay_file.poll() if cfg.relay else None
                if rp is not None:  # the first point, or one moved off a GCS zone set
                    by_name[RELAY[0]].reposition(origin, float(rp["x_m"]), float(rp["y_m"]),
                                                 float(rp["height_m"]), float(rp["radius_m"]))
                    run.relay_point = rp
                    run.relay_moves += 1
                    _say(cfg, f"relay UAV -> ({rp['x_m']:.0f}, {rp['y_m']:.0f}) m at "
                              f"{rp['height_m']:.0f} m")
                if cfg.relay and time.monotonic() - last_relay >= 0.5:
                    last_relay = time.monotonic()
                    relay_seq += 1
                    hub.publish_relay(mission, relay_seq, truth.last, run.relay_point)
                if time.monotonic() - last_print >= 2.0:
                    last_print = time.monotonic()
                    _say(cfg, _progress_line(hub, truth, t0, dur, wall_run0, sim_run0))
                time.sleep(0.05)
            run.sim_rate = (hub.sim_t - sim_run0) / max(time.monotonic() - wall_run0, 1e-6)
            run.faults = faults.record()
            if zone_plan is not None:
                run.zone_schedule = list(zone_plan.applied)
            if shot is not None and shot is not False:
                shot.join()
                if shot.error:
                    _say(cfg, f"monitor picture failed: {shot.error}")
                else:
                    _say(cfg, f"monitor picture: {cfg.monitor_shot}")
            run.statuses = {n: hub.status_of(n) or {} for n, _ in FOLLOWERS}
            if rp_child is not None and rp_child.alive() and run.relay_point is None:
                _say(cfg, "relay point still computing at the end; relay UAV stayed home")
            for c in kids.children:
                if c.name.startswith("companion-"):
                    kids.stop(c)
                    sm = log_match(c, r'^(\{"uav_id".*\})$')
                    if sm is not None:
                        with contextlib.suppress(ValueError):
                            run.summaries[c.name.removeprefix("companion-")] = json.loads(
                                sm.group(1))
            for lk in links:  # before the world closes their sockets
                lk.close()
            kids.send(world, "quit")
    finally:
        for lk in links:
            lk.close()
        hub.close()
    truth.poll()
    run.logs["truth"] = truth_path
    run.wall_s = time.monotonic() - wall0
    save_run(run)
    return run


def save_run(run: MissionRun) -> None:
    """``run.json`` in the report folder: enough to rebuild the run (:func:`load_run`)."""
    cfg = run.config
    doc = {"config": {k: (str(v) if isinstance(v, Path) else v)
                      for k, v in ((f, getattr(cfg, f)) for f in cfg.__dataclass_fields__)},
           "t0_sim_s": run.t0_sim_s, "duration_s": run.duration_s,
           "logs": {k: str(v.relative_to(cfg.out_dir)) for k, v in run.logs.items()},
           "tlogs": {k: str(v.relative_to(cfg.out_dir)) for k, v in run.tlogs.items()},
           "monitor_url": run.monitor_url,
           "relay_point": run.relay_point, "relay_moves": run.relay_moves,
           "zone_schedule": run.zone_schedule,
           "statuses": run.statuses, "wall_s": run.wall_s,
           "sim_rate": run.sim_rate, "summaries": run.summaries, "faults": run.faults}
    (cfg.out_dir / "run.json").write_text(json.dumps(doc, indent=1, default=str) + "\n")


def load_run(out_dir: Path) -> MissionRun:
    """A finished mission rebuilt from its folder (to re-make its report)."""
    from gcs_bridge.urban import load_default_map

    try:
        doc = json.loads((out_dir / "run.json").read_text())
    except (OSError, ValueError) as exc:
        raise MissionError(f"{out_dir}: no readable run.json ({exc})") from None
    c = dict(doc["config"])
    for k in ("table_path", "out_dir", "params_path", "monitor_shot"):
        if c.get(k) is not None:
            c[k] = Path(c[k])
    c["out_dir"] = out_dir
    c["gcs_xyz"] = tuple(c["gcs_xyz"])
    c["extra_companion_args"] = tuple(c.get("extra_companion_args", ()))
    c["overrides"] = tuple(c.get("overrides", ()))
    c["faults"] = tuple(parse_fault(f) for f in c.get("faults", ()))
    c["no_fly_at"] = tuple((float(t), str(f)) for t, f in c.get("no_fly_at", ()))
    cfg = MissionConfig(**c)
    from companion.params import default_params_path

    own = out_dir / "params.toml"  # the mission's own file when it had --set overrides
    params = load_params(own if cfg.overrides and own.is_file()
                         else cfg.params_path or default_params_path())
    route = load_case_route(cfg.case)
    truth = TruthTail(out_dir / "logs" / "truth.jsonl", route, load_default_map(),
                      params.feasible.r_com_max_m, params.feasible.convoy_antenna_height_m,
                      params.nmpc.ts_s, tuple(s for _, s in FOLLOWERS))
    truth.t0_s, truth.end_s = float(doc["t0_sim_s"]), float(doc["duration_s"])
    truth.poll()
    return MissionRun(cfg, params, float(doc["t0_sim_s"]), float(doc["duration_s"]), truth,
                      logs={k: out_dir / v for k, v in doc["logs"].items()},
                      tlogs={k: out_dir / v for k, v in doc["tlogs"].items()},
                      monitor_url=doc.get("monitor_url", ""),
                      relay_point=doc.get("relay_point"), relay_moves=int(doc.get("relay_moves", 0)),
                      zone_schedule=[(float(t), str(f)) for t, f in doc.get("zone_schedule", [])],
                      statuses=doc.get("statuses", {}),
                      wall_s=float(doc.get("wall_s", 0.0)),
                      sim_rate=float(doc.get("sim_rate", 0.0)),
                      summaries=doc.get("summaries", {}), faults=doc.get("faults", {}))


def with_case(cfg: MissionConfig, case: str, guidance: str, out_dir: Path) -> MissionConfig:
    return replace(cfg, case=case, guidance=guidance, out_dir=out_dir)
