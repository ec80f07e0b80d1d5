"""Publishing the relay loiter point, and moving it off the zones the GCS adds.

``relay-gcs relay-point --publish`` puts the point on ``<mission>/relay/point`` every period
and answers queries. With ``--gcs-no-fly`` it also takes the GCS's zone sets (``relay-gcs
no-fly``, the same key, payload and validation as the companions' ``--gcs-no-fly``) and, when
a newer set leaves the loiter circle closer than ``[companion] no_fly_margin_m`` to a zone,
searches again (``find_relay_point`` with the file's zones plus the set's, on a worker thread,
so the old point stays published meanwhile) and publishes the new circle. While no circle
clears the zones the old one stays published, named with the zone it conflicts with
(``zone_conflict``), which the monitor shows in red. Every decision is printed for the
operator, who flies the relay UAV: its loiter waypoint has to be moved by hand (or by the
simulator, which follows ``--out``).
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import json
import math
import queue
import sys
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from companion import messages as m
from companion.guidance import NoFlyZone
from companion.no_fly import NoFlyZones
from companion.params import Params
from gcs_bridge.atomic import write_atomic
from gcs_bridge.relay_follow import RelayZoneWatch, SetCheck
from gcs_bridge.relay_point import (
    ChainStats,
    FollowerOrbits,
    RelayPoint,
    RelayPointError,
    RelaySearch,
    chain_connectivity,
    encode_relay_point,
    find_relay_point,
)


@dataclass(frozen=True, slots=True)
class Found:
    point: RelayPoint
    chain: ChainStats | None

    def describe(self) -> str:
        p = self.point
        return (f"({p.x_m:.0f}, {p.y_m:.0f}) m at {p.height_m:.0f} m, radius {p.radius_m:.0f} m; "
                f"GCS-relay-follower links hold for {100 * p.coverage:.1f}% of (time, phase) samples")


@dataclass(frozen=True, slots=True, eq=False)
class Search:
    """Everything a relay-point search needs but the zones."""

    umap: Any
    gcs_xyz: tuple[float, float, float]
    orbits: FollowerOrbits
    params: Params
    search: RelaySearch
    route_name: str
    chain: bool = True

    def locate(self, zones: tuple[NoFlyZone, ...]) -> Found:
        """The best circle clear of ``zones`` (grown by the margin), with WGS84 where the map
        has an origin; RelayPointError when there is none."""
        rp = find_relay_point(self.umap, self.gcs_xyz, self.orbits, self.params, self.search,
                              route_name=self.route_name, no_fly=zones)
        origin = self.umap.origin
        if origin is not None:
            lat, lon, alt = origin.to_geodetic(np.array([rp.x_m, rp.y_m, rp.height_m]))
            rp = dataclasses.replace(rp, lat_deg=float(lat), lon_deg=float(lon), alt_amsl_m=float(alt))
        stats = (chain_connectivity(self.umap, self.gcs_xyz, self.orbits, self.params, rp)
                 if self.chain else None)
        return Found(rp, stats)


def write_out(path: str | Path, found: Found) -> None:
    """The relay point (and chain figures) as JSON, replaced whole (a reader never sees half)."""
    doc: dict[str, object] = {"relay_point": found.point.as_dict()}
    if found.chain is not None:
        doc["chain"] = found.chain.as_dict()
    write_atomic(path, json.dumps(doc, indent=2) + "\n")


def _say(msg: str) -> None:
    print(f"relay-gcs relay-point: {msg}", flush=True)


class RelayPublisher:
    """The publish loop; ``follow_gcs`` adds the zone-set subscription and the re-search."""

    def __init__(self, key: str, mission: str, found: Found, search: Search, board: NoFlyZones,
                 out: str | Path | None, *, follow_gcs: bool) -> None:
        self.key, self.mission, self.search, self.out = key, mission, search, out
        self.found = found
        self.follow_gcs = follow_gcs
        self.watch = RelayZoneWatch(board, search.params.companion.no_fly_margin_m)
        self.bad_sets = 0
        self.moves = 0
        self._payload = encode_relay_point(found.point)
        self._lock = threading.Lock()
        self._inbox: queue.SimpleQueue[bytes] = queue.SimpleQueue()
        self._pool: cf.ThreadPoolExecutor | None = None
        self._job: cf.Future[Found] | None = None
        self._job_seq = 0

    @property
    def point(self) -> RelayPoint:
        return self.found.point

    def payload(self) -> bytes:
        with self._lock:
            return self._payload

    def _publish_point(self, rp: RelayPoint, chain: ChainStats | None) -> None:
        self.found = Found(rp, chain)
        with self._lock:
            self._payload = encode_relay_point(rp)

    # --- the zone sets ----------------------------------------------------------------
    def on_zone_set(self, payload: bytes) -> None:
        """Zenoh's thread: queue it; the loop decides (one thread owns the state)."""
        self._inbox.put(payload)

    def step(self) -> None:
        """Take the zone sets that arrived and a finished search; called once per period."""
        while True:
            try:
                raw = self._inbox.get_nowait()
            except queue.Empty:
                break
            try:
                msg = m.decode_no_fly(raw)
            except m.PayloadError as exc:
                self.bad_sets += 1
                print(f"relay-gcs relay-point: GCS zone set refused ({exc}); the zones stay as "
                      f"they were", file=sys.stderr, flush=True)
                continue
            p = self.point
            chk = self.watch.offer(msg, p.x_m, p.y_m, p.radius_m)
            if chk is not None:
                self._on_check(chk)
        if self._job is not None and self._job.done():
            self._finish(self._job)

    def _on_check(self, chk: SetCheck) -> None:
        margin = self.watch.margin_m
        n = len(chk.zones.zones)
        if chk.clear:
            near = ("" if not math.isfinite(chk.clearance.clearance_m) else
                    f"; nearest {chk.clearance.zone} {chk.clearance.clearance_m:.0f} m off")
            _say(f"GCS set {chk.seq} ({n} zones in force): the loiter circle clears every zone "
                 f"by the {margin:g} m margin{near}; the relay point stays")
            self._publish_point(dataclasses.replace(self.point, zones_seq=chk.seq,
                                                    zone_conflict=""), self.found.chain)
            return
        c = chk.clearance
        how = "crosses" if c.clearance_m < 0 else "is within the margin of"
        _say(f"GCS set {chk.seq}: the loiter circle {how} zone {c.zone} ({c.clearance_m:.0f} m "
             f"from its edge, {margin:g} m needed); searching again ...")
        self._publish_point(dataclasses.replace(self.point, zones_seq=chk.seq,
                                                zone_conflict=c.zone), self.found.chain)
        self._start_search(chk.seq)

    def _start_search(self, seq: int) -> None:
        if self._job is not None and not self._job.done():
            return  # the running one is checked against the newest zones when it ends
        if self._pool is None:
            self._pool = cf.ThreadPoolExecutor(max_workers=1, thread_name_prefix="relay-search")
        self._job_seq = seq
        self._job = self._pool.submit(self.search.locate, self.watch.zones.zones)

    def _finish(self, job: cf.Future[Found]) -> None:
        self._job = None
        now = self.watch.check(self.point.x_m, self.point.y_m, self.point.radius_m)
        try:
            found = job.result()
        except Exception as exc:  # RelayPointError: no circle; anything else: a bug, said
            if now.clear:
                return self._stays(now.seq)
            if now.seq != self._job_seq:  # a newer set came during the search: its zones
                return self._start_search(now.seq)
            why = str(exc) if isinstance(exc, RelayPointError) else f"search failed: {exc!r}"
            _say(f"no loiter circle clears the zones of GCS set {self._job_seq}: {why}. The "
                 f"relay point stays at ({self.point.x_m:.0f}, {self.point.y_m:.0f}) m and "
                 f"conflicts with {self.point.zone_conflict}: move the relay UAV by hand or "
                 f"lift the zone")
            return None
        if now.clear:  # a newer set lifted the zone during the search: stay
            return self._stays(now.seq)
        p = found.point
        chk = self.watch.check(p.x_m, p.y_m, p.radius_m)
        if not chk.clear:  # a newer set put a zone on the new circle too: again
            self._start_search(chk.seq)
            return
        old = self.point
        self.moves += 1
        self._publish_point(dataclasses.replace(p, zones_seq=chk.seq, zone_conflict=""), found.chain)
        _say(f"relay loiter point moved for GCS set {chk.seq}: from ({old.x_m:.0f}, {old.y_m:.0f}) "
             f"m to {self.found.describe()}")
        if p.lat_deg is not None:
            _say(f"  WGS84 {p.lat_deg:.7f}, {p.lon_deg:.7f}, {p.alt_amsl_m:.1f} m AMSL: move the "
                 f"relay UAV's loiter there (radius {p.radius_m:.0f} m)")
        if self.out:
            try:
                write_out(self.out, self.found)
            except OSError as exc:
                _say(f"could not rewrite {self.out} ({exc}); the new point is published")

    def _stays(self, seq: int) -> None:
        _say(f"GCS set {seq} cleared the loiter circle during the search; the relay point stays")

    # --- the loop ---------------------------------------------------------------------
    def run(self, session: Any, *, period_s: float, count: int | None = None,
            stop: threading.Event | None = None) -> None:
        stop = stop or threading.Event()
        qbl = session.declare_queryable(self.key, lambda q: q.reply(self.key, self.payload()))
        sub = (session.declare_subscriber(m.key_no_fly(self.mission),
                                          lambda s: self.on_zone_set(s.payload.to_bytes()))
               if self.follow_gcs else None)
        what = f"; following the GCS's zone sets on {m.key_no_fly(self.mission)}" if sub else ""
        print(f"publishing on {self.key} every {period_s:g} s{what}; Ctrl-C stops", flush=True)
        sent = 0
        try:
            while not stop.is_set():
                self.step()
                session.put(self.key, self.payload())
                sent += 1
                if count is not None and sent >= count:
                    break
                stop.wait(period_s)
        except KeyboardInterrupt:
            print("relay-gcs relay-point: interrupted", file=sys.stderr)
        finally:
            if sub is not None:
                sub.undeclare()
            qbl.undeclare()
            if self._pool is not None:
                self._pool.shutdown(wait=False, cancel_futures=True)
