"""One companion tick: predict the convoy, look up the orbits, guide, command.

:class:`Companion` owns the flight loop's logic; its edges are small ports (``VehicleLink``
for MAVLink, ``Bus`` for Zenoh, an ``OrbitSource``, a ``Guidance``, an adapter factory and a
``Clock``), so tests drive it with a ManualClock and real or fake edges alike.

``tick()`` once per ``tick_s``: ingest tracks -> vehicle state -> supervisor decision ->
(if commanding) convoy prediction at the horizon stage times -> orbit lookup -> guidance ->
adapter (through the envelope clamp) -> plan and status out, STATUSTEXT on changes,
NAMED_VALUE_FLOAT values, one JSON line in the tick log. ``stream()`` between ticks keeps the
adapter's setpoint stream alive. ``run()`` paces both on the injected clock, measures every
tick against its deadline and counts overruns. Nothing in a tick may raise out of it.

Time bases: the clock's (simulator time in SITL from telemetry, monotonic in flight) for
deadlines, vehicle stamps and guidance; mission time = clock + ``mission_offset_s`` for the
convoy track and the plans exchanged with the pair.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections.abc import Callable
from typing import Any, TextIO

import numpy as np

from companion import messages as m
from companion.adapters.base import Adapter, CommandRefused, KeepsLoiter, Sent
from companion.climb_preview import preview_stages, split_stages
from companion.clock import Clock
from companion.convoy_predict import ConvoyTrack, TrackRejected
from companion.datatypes import Orbit, OrbitLookup, OrbitSource, VehicleState
from companion.guidance import (
    Guidance,
    GuidanceError,
    GuidanceInput,
    GuidanceOutput,
    GuidanceStatus,
    PairPlan,
)
from companion.loop_ports import (
    Bus,
    LoopCounters,
    VehicleLink,
    fixed_lookup,
    in_orbit_tube,
    json_safe,
)
from companion.no_fly import MAX_ZONES, NoFlyZones, clearance_m
from companion.no_fly_live import LiveZones, Offer
from companion.params import Params
from companion.supervisor import STATUS_STATE, Decision, Observation, State, Supervisor

log = logging.getLogger("companion.loop")

SEVERITY_WARNING, SEVERITY_NOTICE, SEVERITY_INFO = 4, 5, 6
# After the pilot takes the mode, guidance stops at once. PX4's priming stream (ignored outside
# OFFBOARD) may resume after this long. It is 0: with a quiet period, an operator who gives
# OFFBOARD back inside it gets a stream PX4 just accepted as live but that has stopped, and
# PX4 fails safe to RTL 1.1 s later (seen in SITL with a 2 s quiet period).
RELEASE_QUIET_S = 0.0
STATUSTEXT_MIN_S = 2.0
# the companion's own HEARTBEAT system_status (MAV_STATE_*) for each state
MAV_STATE = {State.STARTING: 3, State.WAITING: 3, State.ENGAGED: 4, State.DEGRADED: 4,
             State.HOLDING: 4, State.HANDED_BACK: 3, State.RELEASED: 3, State.LINK_LOST: 5}


AdapterFactory = Callable[[str], Adapter]


class Companion:
    def __init__(
        self,
        params: Params,
        *,
        uav_id: str,
        orbits: OrbitSource,
        guidance: Guidance,
        fallback: Guidance,
        link: VehicleLink,
        make_adapter: AdapterFactory,
        clock: Clock,
        bus: Bus | None = None,
        mission_offset_s: float = 0.0,
        log_file: TextIO | None = None,
        stream_hz: float = 10.0,
        cost_timer: Callable[[], float] | None = None,
        expect_pair: bool = True,
        on_tick: Callable[[Decision], object] | None = None,
        approach_m: float | None = None,
        accept_suboptimal: bool = True,
        no_fly: NoFlyZones | None = None,
        gcs_no_fly: bool = False,
    ) -> None:
        self.p = params
        self.uav_id = uav_id
        self.orbits = orbits
        self.guidance = guidance
        self.fallback = fallback
        self.link = link
        self.make_adapter = make_adapter
        self.clock = clock
        self.bus = bus
        self.offset = mission_offset_s
        self.log_file = log_file
        self.stream_period_s = 1.0 / stream_hz
        self.cost_timer = cost_timer
        self.expect_pair = expect_pair
        # Far from the orbit the 3 s NMPC horizon cannot plan the way there: LVFG (globally
        # convergent, circling the way the NMPC does) flies the approach; the NMPC takes over
        # inside a quarter of that distance, already on the orbit and turning its way.
        n_ts = params.nmpc.horizon * params.nmpc.ts_s
        self.approach_m = approach_m if approach_m is not None else 2.0 * params.uav.v0_m_s * n_ts
        self.approaching = False
        self.accept_suboptimal = accept_suboptimal
        self.on_tick = on_tick
        # no-fly zones: the NMPC keeps its plan out of them, grown by no_fly_margin_m (it must
        # be built with at least this many slots); LVFG (the approach, a fallback) gets the
        # same grown zones and turns away from them. Inside/outside and the clearance logged
        # are against the zones as given.
        self.no_fly = no_fly if no_fly is not None else NoFlyZones("", (), ())
        self.guide_zones = self.no_fly.grown(params.companion.no_fly_margin_m)
        # --gcs-no-fly: the GCS's zone sets on top of the file, as many as the guidance's slots
        self.live_zones = LiveZones(self.no_fly, getattr(guidance, "zone_slots", MAX_ZONES)) \
            if gcs_no_fly else None
        self._loiter_clear: Orbit | None = None  # the last orbit whose circle clears them
        self._inside: str | None = None  # the zone the UAV is in, as last said
        self.track = ConvoyTrack()
        self.supervisor = Supervisor(params.companion)
        self.counters = LoopCounters()
        self.counters.zones_flown = len(self.no_fly.zones)
        self.adapter: Adapter | None = None
        self.last_orbit: Orbit | None = None  # the last valid orbit at the convoy's cell
        self.hold_orbit: Orbit | None = None  # the orbit held while the track is stale
        # the NMPC's climb preview: orbits looked up this many stages past the horizon
        self.preview_stages = preview_stages(params.nmpc.ts_s, params.nmpc.climb_preview_s)
        self.ahead: OrbitLookup | None = None
        self.last_output: GuidanceOutput | None = None
        self.last_convoy_xy: tuple[float, float] | None = None
        self.last_decision: Decision | None = None
        self.last_sent: list[Sent] = []
        self._seq = 0
        self._last_text = ("", -math.inf)
        self._released_s = math.inf
        self._t_first: float | None = None  # this companion's first tick (clock time)

    # --- helpers --------------------------------------------------------------------------
    def mission_now(self) -> float:
        return self.clock.now() + self.offset

    def _ingest_tracks(self) -> None:
        if self.bus is None:
            return
        for rec in self.bus.take_tracks():
            try:
                self.track.update(rec.msg, self.mission_now())
            except TrackRejected as exc:
                c = self.counters.track_rejected
                c[exc.kind] = c.get(exc.kind, 0) + 1

    def _ingest_zones(self) -> None:
        """A newer GCS zone set (--gcs-no-fly): flown from this tick, or refused whole when
        it needs more zone slots than the NMPC has; either said once (log and STATUSTEXT)."""
        if self.live_zones is None or self.bus is None:
            return
        rec = self.bus.no_fly_set()
        if rec is None:
            return
        live, msg = self.live_zones, rec.msg
        verdict = live.offer(msg)
        if verdict is Offer.SAME:
            return
        if verdict is Offer.TOO_MANY:
            self.counters.zones_gcs_bad = live.refused
            text = (f"relay {self.uav_id}: GCS no-fly set {msg.seq} refused: "
                    f"{len(live.board.zones) + len(msg.zones.zones)} zones, {live.slots} slots")
            sev = SEVERITY_WARNING
        else:
            self.no_fly = live.zones
            self.guide_zones = self.no_fly.grown(self.p.companion.no_fly_margin_m)
            if self._loiter_clear is not None and not self._zone_clear(self._loiter_clear):
                self._loiter_clear = None  # cleared the old zones, not the new ones
            self.counters.zones_gcs_seq = live.gcs_seq
            text = f"relay {self.uav_id}: no-fly zones now GCS set {msg.seq}: {self.no_fly.describe()}"
            sev = SEVERITY_INFO
        self.counters.zones_flown = len(self.no_fly.zones)
        (log.warning if sev == SEVERITY_WARNING else log.info)("%s", text)
        if not self.link.silent():
            self.link.statustext(sev, text[:200])

    def _pair(self, now_mission: float) -> PairPlan | None:
        if self.bus is None:
            return None
        rec = self.bus.pair_plan()
        if rec is None or not self.bus.pair_alive:
            return None
        msg: m.PlanMsg = rec.msg
        if now_mission - msg.stamp_s > self.p.companion.pair_timeout_s or len(msg.points) < 1:
            return None
        t = np.array([p.t_s for p in msg.points]) - self.offset
        xyz = np.array([[p.x_m, p.y_m, p.z_m] for p in msg.points])
        ts = self.p.nmpc.ts_s
        grid = t[0] + ts * np.arange(max(1, round((t[-1] - t[0]) / ts) + 1))
        res = np.stack([np.interp(grid, t, xyz[:, j]) for j in range(3)], axis=1)
        try:
            return PairPlan(stamp_s=float(t[0]), ts_s=ts, xyz_m=res)
        except GuidanceError:
            return None

    def _pair_pending(self, pair: PairPlan | None, now_s: float) -> bool:
        """The pair is alive but no plan of it yet, early after this companion's start."""
        if pair is not None or not self.expect_pair or self.bus is None or self._t_first is None:
            return False
        return bool(self.bus.pair_alive) and now_s - self._t_first < self.p.companion.pair_timeout_s

    def _adapter(self) -> Adapter | None:
        kind = self.link.autopilot
        if not kind:
            return None
        if self.adapter is None or self.adapter.name != kind:
            self.adapter = self.make_adapter(kind)
        return self.adapter

    def _lookup(self, state: VehicleState, hold: bool) -> tuple[OrbitLookup | None, bool]:
        """Orbits for stages k = 0..N, and whether the convoy's own cell is valid."""
        n = self.guidance.horizon
        ts = self.guidance.ts_s
        self.ahead = None
        m = self.preview_stages
        times = np.asarray(state.stamp_s + self.offset + ts * np.arange(n + 1 + m),
                           dtype=np.float64)
        if hold:
            o = self.hold_orbit or self.last_orbit
            return (fixed_lookup(o, n + 1) if o is not None else None), False
        pred = self.track.predict(times, self.mission_now())
        self.last_convoy_xy = (float(pred.xy_m[0, 0]), float(pred.xy_m[0, 1]))
        lk, self.ahead = split_stages(self.orbits.lookup(pred.xy_m), n + 1)
        valid = np.asarray(lk.valid, dtype=bool) & np.isfinite(lk.height_m)
        now_valid = bool(valid[0])
        if now_valid:
            self.last_orbit = Orbit(float(lk.centre_xy_m[0, 0]), float(lk.centre_xy_m[0, 1]),
                                    float(lk.height_m[0]), self.p.orbit.r_d_m)
            if self._zone_clear(self.last_orbit):
                self._loiter_clear = self.last_orbit
        elif self.last_orbit is not None:  # convoy outside the table: hold the last valid orbit
            self.ahead = None
            return fixed_lookup(self.last_orbit, n + 1), False
        self.hold_orbit = self.last_orbit
        if not valid.any():
            return None, False
        return lk, now_valid

    # --- the tick -------------------------------------------------------------------------
    def tick(self) -> Decision:
        t0 = self.clock.now()
        c0 = self.cost_timer() if self.cost_timer else 0.0
        self.counters.ticks += 1
        if self._t_first is None:
            self._t_first = t0
        self._ingest_tracks()
        self._ingest_zones()
        now_m = t0 + self.offset
        link_ok = not self.link.silent()
        state = self.link.state() if link_ok else None
        adapter = self._adapter()
        mode = state.mode if state is not None else ""
        age = self.track.age_s(now_m)
        pair = self._pair(now_m)
        lookup: OrbitLookup | None = None
        now_valid = False
        if state is not None and self.track.has_track:
            holding = age > self.p.companion.track_predict_s
            try:
                lookup, now_valid = self._lookup(state, holding)
            except Exception as exc:  # a damaged table page, a bad prediction: no orbit
                self.counters.lookup_errors += 1
                log.warning("orbit lookup failed: %s: %s", exc.__class__.__name__, exc)
        obs = Observation(
            autopilot_seen=adapter is not None,
            link_ok=link_ok,
            mode=mode,
            in_control=adapter is not None and state is not None and adapter.in_control(mode),
            have_state=state is not None,
            track_age_s=age,
            have_orbit=lookup is not None,
            orbit_now_valid=now_valid,
            pair_ok=pair is not None or not self.expect_pair,
            pair_pending=self._pair_pending(pair, t0),
        )
        d = self.supervisor.step(obs)
        self.link.system_status = MAV_STATE[d.state]
        if d.state == State.RELEASED and (self.last_decision is None
                                          or self.last_decision.state != State.RELEASED):
            self._released_s = t0
        sent: list[Sent] = []
        out: GuidanceOutput | None = None
        if d.release and adapter is not None:
            adapter.release()
            self.counters.releases += 1
        if d.hand_back and adapter is not None and (self.hold_orbit or self.last_orbit):
            orbit = self.hold_orbit or self.last_orbit
            assert orbit is not None
            # the autopilot circles it alone: the last orbit clear of the zones (none yet: this one)
            orbit = self._clear_loiter(orbit) or orbit
            try:
                sent = adapter.hold(orbit, state, t0)
                self.counters.hand_backs += 1
            except CommandRefused as exc:
                self.counters.refused += 1
                log.warning("hand-back refused: %s", exc)
        if d.command and state is not None and lookup is not None and adapter is not None:
            if self.last_decision is None or not self.last_decision.command:
                sent += adapter.engage(state, t0)
            self._aim_loiter(adapter, lookup)
            out = self._guide(state, lookup, pair)
            if out is not None:
                if out.status in (GuidanceStatus.FALLBACK_SHIFT, GuidanceStatus.FALLBACK_LVFG):
                    d = self.supervisor.amend(d, "solver_fallback")
                sent += self._send(adapter, out, state, t0)
        elif adapter is not None and state is not None and state.armed and (
                d.state == State.WAITING
                or (d.state == State.RELEASED and t0 - self._released_s >= RELEASE_QUIET_S)):
            # PX4 only (ArduPlane sends nothing): the setpoint stream OFFBOARD needs, which
            # PX4 ignores outside OFFBOARD (the aircraft's own attitude held: the switch
            # changes nothing; in OFFBOARD without a command, a point it loiters about)
            try:
                sent += adapter.prime(state, t0)
            except CommandRefused as exc:  # a non-finite or absurd state: nothing sent
                self.counters.refused += 1
                log.warning("prime refused: %s", exc)
        self.last_output = out
        self.last_sent = sent
        self._watch_zones(state)
        self._report(d, state, out, lookup, now_valid)
        elapsed = self.clock.now() - t0
        if elapsed > self.p.companion.tick_s:
            self.counters.overruns += 1
        cost = self.cost_timer() - c0 if self.cost_timer else None
        if cost is not None:
            self.counters.tick_cost_s.append(cost)
        self._log_line(t0, elapsed, d, state, lookup, out, sent, age, cost)
        self.last_decision = d
        if self.on_tick is not None:
            self.on_tick(d)
        return d

    def _watch_zones(self, state: VehicleState | None) -> None:
        """Count the ticks spent inside a no-fly zone; say each entry and exit (a warning)."""
        if not self.no_fly.zones or state is None:
            return
        inside = self.no_fly.zone_at(state.x_m, state.y_m)
        if inside is not None:
            self.counters.no_fly_inside += 1
        if inside != self._inside:
            text = (f"relay {self.uav_id}: inside no-fly zone {inside}" if inside is not None
                    else f"relay {self.uav_id}: out of no-fly zone {self._inside}")
            log.warning("%s", text)
            if not self.link.silent():
                self.link.statustext(SEVERITY_WARNING, text)
            self._inside = inside

    def _zone_clear(self, orbit: Orbit) -> bool:
        """Whether the circle the autopilot would fly about the orbit alone (r_d, or
        ArduPlane's loiter radius at the speed last sent where wider) stays out of every zone
        grown by the margin."""
        c = clearance_m(orbit.centre_x_m, orbit.centre_y_m, self.guide_zones)
        if c is None:
            return True
        radius = orbit.radius_m
        if isinstance(self.adapter, KeepsLoiter):
            radius = max(radius, self.adapter.circle_radius_m(orbit))
        return c >= radius

    def _clear_loiter(self, orbit: Orbit) -> Orbit | None:
        """The orbit an autopilot's own loiter may circle (ArduPlane's kept loiter point, a
        hand-back): no NMPC keeps that circle out of the zones, so one crossing a zone (grown
        by the margin) is replaced by the last clear orbit (None: none seen yet), counted
        and logged (the first and every 20th)."""
        if self._zone_clear(orbit):
            return orbit
        self.counters.loiter_zone_held += 1
        if self.counters.loiter_zone_held % 20 == 1:
            log.warning("loiter circle at (%.0f, %.0f) m crosses a no-fly zone: %s (%d so far)",
                        orbit.centre_x_m, orbit.centre_y_m,
                        "the last clear orbit is handed over instead" if self._loiter_clear
                        else "no clear orbit seen yet", self.counters.loiter_zone_held)
        return self._loiter_clear

    def _aim_loiter(self, adapter: Adapter, lookup: OrbitLookup) -> None:
        """ArduPlane: its own GUIDED loiter point follows the current orbit (stage 0, else the
        last valid one), so a dead companion leaves it circling there; the adapter's command
        sends it first when due (DO_REPOSITION cancels a CHANGE_HEADING target, which the
        same command then re-sends), and nothing at all when the command is refused."""
        if not isinstance(adapter, KeepsLoiter):
            return
        if bool(lookup.valid[0]):
            orbit: Orbit | None = Orbit(
                float(lookup.centre_xy_m[0, 0]), float(lookup.centre_xy_m[0, 1]),
                float(lookup.height_m[0]), self.p.orbit.r_d_m)
        else:
            orbit = self.last_orbit
        adapter.aim_loiter(self._clear_loiter(orbit) if orbit is not None else None)
        counts = getattr(adapter, "loiter_counts", None)
        if isinstance(counts, dict):
            self.counters.guided_loiter = dict(counts)

    def _guide(self, state: VehicleState, lookup: OrbitLookup,
               pair: PairPlan | None) -> GuidanceOutput | None:
        inp = GuidanceInput(state=state, orbits=lookup, radius_m=self.p.orbit.r_d_m, pair=pair,
                            no_fly=self.guide_zones, ahead=self.ahead)
        c = lookup.centre_xy_m[0]
        far = abs(math.hypot(state.x_m - float(c[0]), state.y_m - float(c[1]))
                  - self.p.orbit.r_d_m)
        far = max(far, abs(state.z_m - float(lookup.height_m[0])))
        if not math.isfinite(far) or far > self.approach_m:
            self.approaching = True
        elif far < 0.25 * self.approach_m:
            self.approaching = False
        laws = (self.fallback,) if self.approaching else (self.guidance, self.fallback)
        why = ""  # why the law before the one that flies did not (for the tick log)
        for g in laws:
            try:
                out = g.step(inp)
            except Exception as exc:  # a broken solver must not crash the loop: next law
                self.counters.guidance_errors += 1
                log.warning("guidance %s raised %s: %s", g.name, exc.__class__.__name__, exc)
                why = f"{g.name} raised {exc.__class__.__name__}"
                continue
            if out.status == GuidanceStatus.SUBOPTIMAL and not self.accept_suboptimal \
                    and g is not self.fallback:
                self.counters.guidance_status["suboptimal_rejected"] = \
                    self.counters.guidance_status.get("suboptimal_rejected", 0) + 1
                why = f"{g.name} suboptimal, rejected"
                g.not_flown()  # (so a failed solve next tick does not shift it)
                continue  # an iterate stopped at max_iter: LVFG flies this tick
            if g is self.fallback and out.status == GuidanceStatus.OK and not self.approaching:
                detail = "; ".join(x for x in (why, "LVFG", out.detail) if x)
                out = GuidanceOutput(out.plan, out.command, GuidanceStatus.FALLBACK_LVFG,
                                     out.solve_time_s, out.iterations, out.cost, detail)
            k = out.status.value
            self.counters.guidance_status[k] = self.counters.guidance_status.get(k, 0) + 1
            return out
        return None

    def _send(self, adapter: Adapter, out: GuidanceOutput, state: VehicleState,
              t0: float) -> list[Sent]:
        plan_pts = tuple(
            (out.plan.stamp_s + k * out.plan.ts_s, float(r[0]), float(r[1]), float(r[2]))
            for k, r in enumerate(out.plan.positions())
        )
        try:
            sent = adapter.command(out.command, state, t0, plan_pts)
        except CommandRefused as exc:
            self.counters.refused += 1
            log.warning("command refused: %s", exc)
            return []
        self.counters.commands += 1
        if self.bus is not None:
            self._seq += 1
            pts = tuple(m.PlanPoint(t + self.offset, x, y, z) for t, x, y, z in plan_pts)
            if all(math.isfinite(v) for p in pts for v in (p.t_s, p.x_m, p.y_m, p.z_m)):
                self.bus.publish_plan(m.PlanMsg(self.uav_id, self._seq, pts[0].t_s, pts))
        return sent

    def stream(self) -> list[Sent]:
        """Between ticks: keep the adapter's setpoint stream alive (only while commanding)."""
        d = self.last_decision
        if d is None or not d.command or self.adapter is None or self.link.silent():
            return []
        return self.adapter.stream(self.link.state(), self.clock.now())

    # --- reporting ------------------------------------------------------------------------
    def _report(self, d: Decision, state: VehicleState | None, out: GuidanceOutput | None,
                lookup: OrbitLookup | None, now_valid: bool) -> None:
        now = self.clock.now()
        prev = self.last_decision
        if d.changed and not self.link.silent():
            # every change of state is said at once, except engaged <-> degraded (a solver
            # fallback that comes and goes) which, like a change of reasons, is said at most
            # every STATUSTEXT_MIN_S so the GCS link is not flooded
            flapping = prev is not None and {prev.state, d.state} <= {State.ENGAGED,
                                                                     State.DEGRADED}
            state_changed = (prev is None or prev.state != d.state) and not flapping
            text = f"relay {self.uav_id}: {d.text}"
            if state_changed or (text != self._last_text[0]
                                 and now - self._last_text[1] >= STATUSTEXT_MIN_S):
                sev = SEVERITY_INFO if d.state == State.ENGAGED else SEVERITY_WARNING
                self.link.statustext(sev, text)
                self._last_text = (text, now)
        orbit = None
        if d.command and lookup is not None and bool(lookup.valid[0]):
            orbit = Orbit(float(lookup.centre_xy_m[0, 0]), float(lookup.centre_xy_m[0, 1]),
                          float(lookup.height_m[0]), self.p.orbit.r_d_m)
        err = in_area = leaves = None
        if orbit is not None and state is not None:
            r = math.hypot(state.x_m - orbit.centre_x_m, state.y_m - orbit.centre_y_m)
            err = abs(r - orbit.radius_m)
            in_area = in_orbit_tube(state.x_m, state.y_m, state.z_m, orbit.centre_x_m,
                               orbit.centre_y_m, orbit.height_m, orbit.radius_m)
            self.link.named_value_float("orb_err", err)
            self.link.named_value_float("in_area", 1.0 if in_area else 0.0)
            if out is not None and lookup is not None:
                pos = out.plan.positions()
                n = min(len(pos), len(lookup.height_m))
                leaves = not all(in_orbit_tube(
                    float(pos[k, 0]), float(pos[k, 1]), float(pos[k, 2]),
                    float(lookup.centre_xy_m[k, 0]), float(lookup.centre_xy_m[k, 1]),
                    float(lookup.height_m[k]), orbit.radius_m) for k in range(n))
        if out is not None:
            self.link.named_value_float("solve_ms", out.solve_time_s * 1e3)
        if self.bus is None:
            return
        counters = self.counters.flat()
        counters.update({f"mav_{k}": v for k, v in self.link.counters.items()})
        counters.update({f"zenoh_{k}": v for k, v in self.bus.counters_copy().items()})
        self._seq += 1
        self.bus.publish_status(m.StatusMsg(
            uav_id=self.uav_id, seq=self._seq, stamp_s=now + self.offset,
            state=STATUS_STATE[d.state], reason=d.text[:500],
            autopilot=self.link.autopilot, mode=state.mode if state else "",
            position_m=(state.x_m, state.y_m, state.z_m) if state else None,
            course_rad=state.chi_rad if state else None,
            orbit=(orbit.centre_x_m, orbit.centre_y_m, orbit.height_m, orbit.radius_m)
            if orbit else None,
            in_area=in_area,
            leaves_area_in_horizon=leaves,
            solve_ms=out.solve_time_s * 1e3 if out else None,
            counters={k: v for k, v in list(counters.items())[:64]},
        ))

    def _log_line(self, t0: float, elapsed: float, d: Decision, state: VehicleState | None,
                  lookup: OrbitLookup | None, out: GuidanceOutput | None, sent: list[Sent],
                  age: float, cost_s: float | None = None) -> None:
        if self.log_file is None:
            return
        rec: dict[str, Any] = {
            "t": round(t0, 3), "tick": self.counters.ticks, "state": d.state.value,
            "reasons": list(d.reasons), "elapsed_s": round(elapsed, 5),
            "track_age_s": round(age, 3) if math.isfinite(age) else None,
        }
        if cost_s is not None:
            rec["cost_ms"] = round(cost_s * 1e3, 3)
        if state is not None:
            rec["uav"] = [round(v, 2) for v in (state.x_m, state.y_m, state.z_m, state.chi_rad,
                                                state.airspeed_m_s, state.turn_rate_rad_s)]
            rec["mode"] = state.mode
        if lookup is not None:
            rec["orbit0"] = [round(float(v), 2) for v in (*lookup.centre_xy_m[0],
                                                           lookup.height_m[0])]
        if state is not None and self.no_fly.zones:
            rec["nfz_m"] = round(clearance_m(state.x_m, state.y_m, self.no_fly.zones) or 0.0, 2)
        if self.last_convoy_xy is not None:
            rec["convoy"] = [round(v, 2) for v in self.last_convoy_xy]
        if out is not None:
            c = out.command
            rec["cmd"] = [round(v, 3) for v in (c.airspeed_m_s, c.turn_rate_rad_s,
                                                c.climb_rate_m_s)]
            rec["u_wgamma"] = round(c.path_angle_rate_rad_s, 4)  # Table II's u_gamma effort
            rec["guidance"] = "approach" if self.approaching else out.status.value
            rec["plan"] = [[round(float(v), 1) for v in row] for row in out.plan.positions()]
            rec["solve_ms"] = round(out.solve_time_s * 1e3, 2)
            if out.detail:  # e.g. the fallback's reason, "wrong-way recovery"
                rec["detail"] = out.detail
        if sent:
            rec["sent"] = [{"kind": s.kind, **{k: round(v, 4) for k, v in s.values.items()},
                            **({"clamped": list(s.clamped)} if s.clamped else {})} for s in sent]
        self.log_file.write(json.dumps(json_safe(rec), allow_nan=False, default=str) + "\n")
        self.log_file.flush()

    # --- pacing ---------------------------------------------------------------------------
    def run(self, stop: threading.Event, max_ticks: int | None = None) -> None:
        """Tick every ``tick_s`` and stream in between, on the injected clock, until stopped."""
        tick_s = self.p.companion.tick_s
        next_tick = self.clock.now()
        n = 0
        last_tick_wall = time.monotonic()
        while not stop.is_set() and (max_ticks is None or n < max_ticks):
            now = self.clock.now()
            # a clock fed by telemetry stops with the autopilot: tick on wall time then, so
            # the silence is noticed, reported and nothing more is commanded
            stalled = time.monotonic() - last_tick_wall > 2.0 * tick_s + 1.0
            if now >= next_tick or stalled:
                last_tick_wall = time.monotonic()
                try:
                    self.tick()
                except Exception as exc:  # the last line of defence: count, log, carry on
                    self.counters.guidance_errors += 1
                    log.exception("tick failed: %s", exc)
                n += 1
                if now >= next_tick:
                    next_tick += tick_s
                now = self.clock.now()
                if now >= next_tick + 10.0 * tick_s:  # the clock jumped (first telemetry
                    next_tick = now + tick_s       # time, a simulator reset): not overruns
                elif now >= next_tick and not stalled:  # overran its period: skip, no pile-up
                    missed = int((now - next_tick) // tick_s) + 1
                    self.counters.missed_ticks += missed
                    next_tick += missed * tick_s
            try:
                self.stream()
            except Exception as exc:
                log.warning("stream failed: %s", exc)
            self.clock.sleep_until(min(next_tick, now + self.stream_period_s))
