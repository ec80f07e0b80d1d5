"""What the operator monitor knows, built only from Zenoh payloads (pure: no I/O).

Every payload is validated with the contract's decoders; a bad one is counted by kind and
dropped. Ages are measured on the monitor's own clock from when a message was received
(mission stamps may be simulator time), and anything older than ``stale_s`` is reported
stale. The relay chain is a graph search: nodes GCS, every UAV with a fresh position, and
the convoy; an edge wherever ``link(a, b)`` (LOS and range, ``gcs_bridge.feasible``) holds.
"""

from __future__ import annotations

import json
import math
import threading
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from companion import messages as m
from companion.clock import Clock
from companion.no_fly import NoFlyZones
from companion.no_fly_live import GCS_PREFIX

#: link(a_xyz, b_xyz) -> True where the two points can talk (LOS within range)
LinkFn = Callable[[tuple[float, float, float], tuple[float, float, float]], bool]

TRAIL_MAX = 240
FAILURE_WORDS = ("fail", "overrun", "error", "bad", "timeout", "lost", "drop", "no_fly")
# counters that are not failures but change what the UAV would do alone (docs/operator.md):
# loiter_zone_held, the autopilot's loiter held at the last orbit clear of the no-fly zones
NOTICE_WORDS = ("held",)


@dataclass(slots=True)
class UavView:
    status: m.StatusMsg | None = None
    status_rx_s: float = -math.inf
    plan: m.PlanMsg | None = None
    plan_rx_s: float = -math.inf
    alive: bool | None = None
    trail: deque[tuple[float, float, float]] = field(default_factory=lambda: deque(maxlen=TRAIL_MAX))


class MonitorState:
    def __init__(
        self,
        clock: Clock,
        *,
        stale_s: float = 3.0,
        gcs_xyz: tuple[float, float, float] | None = None,
        convoy_antenna_m: float = 2.0,
        link: LinkFn | None = None,
        link_note: str = "",
        r_com_max_m: float | None = None,
        no_fly: NoFlyZones | None = None,
    ) -> None:
        self.clock = clock
        self.no_fly = no_fly if no_fly is not None else NoFlyZones("", (), ())
        self.stale_s = stale_s
        self.gcs_xyz = gcs_xyz
        self.convoy_antenna_m = convoy_antenna_m
        self.link = link
        self.link_note = link_note
        self.r_com_max_m = r_com_max_m
        self.track: m.ConvoyTrackMsg | None = None
        self.track_rx_s = -math.inf
        self.uavs: dict[str, UavView] = {}
        self.gcs_alive: bool | None = None
        self.relay_point: dict[str, Any] | None = None
        self.relay_rx_s = -math.inf
        self.gcs_no_fly: m.NoFlyMsg | None = None  # the newest zone set relay-gcs no-fly sent
        self.bad: Counter[str] = Counter()
        self.received: Counter[str] = Counter()
        self._lock = threading.Lock()

    # --- ingest (called from Zenoh callbacks) ---------------------------------------------
    def _uav(self, uav_id: str) -> UavView:
        if uav_id not in self.uavs:
            if len(self.uavs) >= 32:
                raise m.PayloadError("size", "more than 32 UAVs")
            self.uavs[uav_id] = UavView()
        return self.uavs[uav_id]

    def on_track(self, payload: bytes) -> None:
        try:
            msg = m.decode_track(payload)
        except m.PayloadError as exc:
            self.bad[f"track/{exc.kind}"] += 1
            return
        with self._lock:
            self.track, self.track_rx_s = msg, self.clock.now()
            self.received["track"] += 1

    def _for_uav(self, what: str, key: str, payload: bytes, decode: Any) -> Any:
        """Decode a per-UAV payload whose uav_id must match its key; count and drop a bad
        one (returns None). Call with the lock held; returns (msg, uav state)."""
        try:
            msg = decode(payload)
            if key and not key.endswith(f"/uav/{msg.uav_id}/{what}"):
                raise m.PayloadError("field", f"uav_id {msg.uav_id!r} does not match key {key}")
            return msg, self._uav(msg.uav_id)
        except m.PayloadError as exc:
            self.bad[f"{what}/{exc.kind}"] += 1
            return None

    def on_status(self, key: str, payload: bytes) -> None:
        with self._lock:
            got = self._for_uav("status", key, payload, m.decode_status)
            if got is None:
                return
            msg, u = got
            u.status, u.status_rx_s = msg, self.clock.now()
            if msg.position_m is not None:
                u.trail.append(msg.position_m)
            self.received["status"] += 1

    def on_plan(self, key: str, payload: bytes) -> None:
        with self._lock:
            got = self._for_uav("plan", key, payload, m.decode_plan)
            if got is None:
                return
            msg, u = got
            u.plan, u.plan_rx_s = msg, self.clock.now()
            self.received["plan"] += 1

    def on_liveliness(self, key: str, alive: bool) -> None:
        with self._lock:
            if key.endswith("/alive/gcs"):
                self.gcs_alive = alive
                return
            _head, sep, uav_id = key.rpartition("/alive/uav/")
            if sep and uav_id and "/" not in uav_id:
                try:
                    self._uav(uav_id).alive = alive
                except m.PayloadError:
                    self.bad["liveliness/size"] += 1

    def on_relay_point(self, payload: bytes) -> None:
        from gcs_bridge.relay_point import RelayPointError, decode_relay_point

        try:
            rp = decode_relay_point(payload)
        except RelayPointError:
            self.bad["relay/field"] += 1
            return
        with self._lock:
            self.relay_point, self.relay_rx_s = rp.as_dict(), self.clock.now()

    def on_no_fly(self, payload: bytes) -> None:
        """A GCS zone set (relay-gcs no-fly): the newest by (stamp, seq) is drawn with the
        file's zones, named gcs:NAME as the companions name them."""
        try:
            msg = m.decode_no_fly(payload)
        except m.PayloadError as exc:
            self.bad[f"no_fly/{exc.kind}"] += 1
            return
        with self._lock:
            old = self.gcs_no_fly
            if old is None or (msg.stamp_s, msg.seq) > (old.stamp_s, old.seq):
                self.gcs_no_fly = msg
            self.received["no_fly"] += 1

    def zones(self) -> NoFlyZones:
        """The zones drawn: the monitor's file, plus the GCS's newest set."""
        g = self.gcs_no_fly
        if g is None:
            return self.no_fly
        return self.no_fly.plus(g.zones, GCS_PREFIX, self.no_fly.path)

    # --- snapshot -----------------------------------------------------------------------
    def _age(self, rx_s: float, now: float) -> float | None:
        return None if not math.isfinite(rx_s) else max(0.0, now - rx_s)

    def _chain(self, now: float) -> dict[str, Any]:
        if self.link is None:
            return {"state": "unknown", "why": self.link_note or "no LOS model loaded", "path": []}
        if self.gcs_xyz is None:
            return {"state": "unknown", "why": "GCS position not given (--gcs X,Y,Z)", "path": []}
        if self.track is None or now - self.track_rx_s > self.stale_s:
            return {"state": "unknown", "why": "no fresh convoy track", "path": []}
        c = self.track.recent[-1]
        nodes: dict[str, tuple[float, float, float]] = {"GCS": self.gcs_xyz}
        for uid, u in sorted(self.uavs.items()):
            s = u.status
            if s is not None and s.position_m is not None and now - u.status_rx_s <= self.stale_s:
                nodes[uid] = s.position_m
        nodes["convoy"] = (c.x_m, c.y_m, self.convoy_antenna_m)
        path, links = self._search(nodes)
        ok = bool(path)
        stale_uavs = [uid for uid in self.uavs if uid not in nodes]
        why = "" if ok else "no LOS/range path from the GCS to the convoy"
        if not ok and stale_uavs:
            why += f" (stale or unplaced: {', '.join(sorted(stale_uavs))})"
        out: dict[str, Any] = {"state": "connected" if ok else "broken", "why": why, "path": path,
                               "links": links}
        rp = self.relay_point
        if not ok and rp is not None and now - self.relay_rx_s <= 10 * self.stale_s:
            # what-if: a relay UAV at the published loiter point (it may fly there unreported)
            alt = dict(nodes)
            alt["relay point"] = (float(rp["x_m"]), float(rp["y_m"]), float(rp["height_m"]))
            alt["convoy"] = alt.pop("convoy")
            out["with_relay_point"] = "connected" if self._search(alt)[0] else "broken"
        return out

    def _search(self, nodes: dict[str, tuple[float, float, float]]) -> tuple[list[str], list[list[str]]]:
        """Breadth-first GCS -> convoy over the usable links: (path or [], links)."""
        assert self.link is not None
        names = list(nodes)
        links: list[list[str]] = []
        adj: dict[str, list[str]] = {n: [] for n in names}
        for i, a in enumerate(names):
            for b in names[i + 1:]:
                if self.link(nodes[a], nodes[b]):
                    adj[a].append(b)
                    adj[b].append(a)
                    links.append([a, b])
        prev: dict[str, str | None] = {"GCS": None}
        queue = ["GCS"]
        while queue:
            n = queue.pop(0)
            for nb in adj[n]:
                if nb not in prev:
                    prev[nb] = n
                    queue.append(nb)
        path: list[str] = []
        if "convoy" in prev:
            k: str | None = "convoy"
            while k is not None:
                path.append(k)
                k = prev[k]
            path.reverse()
        return path, links

    def _los_check(self, u: UavView, now: float) -> tuple[bool | None, bool | None]:
        """The monitor's own ground-truth check of a UAV: (in area now, leaves in horizon).

        In area = LOS and range from the convoy antenna to the UAV; leaves = some point of the
        UAV's plan is out of LOS/range of where the track puts the convoy at that time.
        None where the data to decide is missing or stale.
        """
        s, t = u.status, self.track
        if (self.link is None or s is None or s.position_m is None or t is None
                or now - u.status_rx_s > self.stale_s or now - self.track_rx_s > self.stale_s):
            return None, None
        c = t.recent[-1]
        ant = self.convoy_antenna_m
        now_in = self.link((c.x_m, c.y_m, ant), s.position_m)
        if u.plan is None or now - u.plan_rx_s > self.stale_s:
            return now_in, None
        pts = (*t.recent, *t.planned)
        tt = np.array([p.t_s for p in pts])
        xs, ys = np.array([p.x_m for p in pts]), np.array([p.y_m for p in pts])
        leaves = False
        for q in u.plan.points:
            cx, cy = float(np.interp(q.t_s, tt, xs)), float(np.interp(q.t_s, tt, ys))
            if not self.link((cx, cy, ant), (q.x_m, q.y_m, q.z_m)):
                leaves = True
                break
        return now_in, leaves

    def snapshot(self) -> dict[str, Any]:
        with self._lock:
            now = self.clock.now()
            track: dict[str, Any] | None = None
            if self.track is not None:
                t = self.track
                age = self._age(self.track_rx_s, now)
                track = {
                    "seq": t.seq, "stamp_s": t.stamp_s, "fix_ok": t.fix_ok, "source": t.source,
                    "recent": [[p.x_m, p.y_m] for p in t.recent],
                    "planned": [[p.x_m, p.y_m] for p in t.planned],
                    "age_s": age, "stale": age is None or age > self.stale_s,
                }
            uavs: list[dict[str, Any]] = []
            zones = self.zones()
            gcs_seq = self.gcs_no_fly.seq if self.gcs_no_fly is not None else None
            for uid, u in sorted(self.uavs.items()):
                s = u.status
                sage = self._age(u.status_rx_s, now)
                page = self._age(u.plan_rx_s, now)
                failures = {k: v for k, v in (s.counters.items() if s else ())
                            if v and any(w in k.lower() for w in FAILURE_WORDS)}
                notices = {k: v for k, v in (s.counters.items() if s else ())
                           if v and k not in failures and any(w in k.lower() for w in NOTICE_WORDS)}
                los_in, los_leaves = self._los_check(u, now)
                pos = s.position_m if s and s.position_m else None
                uavs.append({
                    "in_no_fly": None if pos is None else zones.zone_at(pos[0], pos[1]),
                    # the zones it flies, and whether it is on the GCS's newest set
                    "zones": None if s is None or "zones_flown" not in s.counters else {
                        "flown": s.counters["zones_flown"],
                        "gcs_seq": s.counters.get("zones_gcs_seq", 0),
                        "behind": gcs_seq is not None and s.counters.get("zones_gcs_seq", 0) < gcs_seq},
                    "id": uid,
                    "alive": u.alive,
                    "state": s.state if s else None, "reason": s.reason if s else "",
                    "autopilot": s.autopilot if s else "", "mode": s.mode if s else "",
                    "position": list(s.position_m) if s and s.position_m else None,
                    "course_rad": s.course_rad if s else None,
                    "orbit": list(s.orbit) if s and s.orbit else None,
                    "in_area": s.in_area if s else None,
                    "leaves_area_in_horizon": s.leaves_area_in_horizon if s else None,
                    "in_area_los": los_in, "leaves_los": los_leaves,
                    "solve_ms": s.solve_ms if s else None,
                    "counters": dict(s.counters) if s else {},
                    "failures": failures,
                    "notices": notices,
                    "trail": [list(p) for p in u.trail],
                    "plan": [[p.x_m, p.y_m, p.z_m] for p in u.plan.points] if u.plan else [],
                    "status_age_s": sage, "plan_age_s": page,
                    "stale": sage is None or sage > self.stale_s,
                    "plan_stale": page is None or page > self.stale_s,
                })
            rage = self._age(self.relay_rx_s, now)
            chain = self._chain(now)
            return {
                "now_s": now, "stale_s": self.stale_s, "track": track, "uavs": uavs,
                "gcs": {"alive": self.gcs_alive,
                        "position": list(self.gcs_xyz) if self.gcs_xyz else None,
                        "r_com_max_m": self.r_com_max_m},
                "relay_point": None if self.relay_point is None else
                {**self.relay_point, "age_s": rage, "stale": rage is None or rage > 10 * self.stale_s,
                 **self._relay_zones(zones, gcs_seq)},
                "chain": chain,
                "no_fly": [{"name": n, "x_m": z.centre_x_m, "y_m": z.centre_y_m,
                            "radius_m": z.radius_m}
                           for n, z in zip(zones.names, zones.zones, strict=True)],
                "no_fly_gcs_seq": gcs_seq,
                "bad": dict(self.bad), "received": dict(self.received),
            }

    def _relay_zones(self, zones: NoFlyZones, gcs_seq: int | None) -> dict[str, Any]:
        """The relay circle against the zones drawn: the zone it crosses (as given, not grown:
        its autopilot flies the circle itself), and whether its publisher has not checked it
        against the GCS's newest set (``relay-gcs relay-point`` without ``--gcs-no-fly``)."""
        from gcs_bridge.relay_follow import circle_clearance

        rp = self.relay_point
        assert rp is not None
        c = circle_clearance(float(rp["x_m"]), float(rp["y_m"]), float(rp["radius_m"]), zones)
        return {"crosses_no_fly": c.zone if c.clearance_m < 0 else None,
                "zones_behind": gcs_seq is not None and int(rp.get("zones_seq", 0)) < gcs_seq}

    def snapshot_json(self) -> bytes:
        return json.dumps(self.snapshot(), allow_nan=False, default=_jsonable).encode("utf-8")


def _jsonable(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"not JSON-serialisable: {type(o).__name__}")


def exact_link(umap: Any, r_com_max_m: float) -> LinkFn:
    """The ground-truth link test: LOS through the map's buildings and range (feasible)."""
    from gcs_bridge.relay_point import _visible

    vis = _visible()  # single-threaded: one point per call

    def link(a: tuple[float, float, float], b: tuple[float, float, float]) -> bool:
        return bool(vis(umap, np.asarray(a, float), np.asarray([b], float), r_com_max_m)[0])

    return link
