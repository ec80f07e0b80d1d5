"""The companion's Zenoh side: convoy track and pair plan in, own plan and status out.

Key expressions and payloads are those of :mod:`companion.messages`. Subscribed payloads are
decoded (validated) in Zenoh's callback thread; a bad one is counted per kind
("track_json", "plan_field", "plan_wrong_uav", ...), logged once per kind and dropped. A
liveliness token ``alive/uav/<id>`` says this companion is up; the pair's token and the GCS's
(``alive/gcs``) are watched so the supervisor knows who is alive.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import zenoh

from companion import messages as m
from companion.drop_counter import DropCounters
from companion.zenoh_session import ZenohOptions, open_session

log = logging.getLogger("companion.zenoh")


@dataclass(frozen=True, slots=True)
class Received:
    """A decoded message and when it arrived (on the companion's clock)."""

    msg: Any
    rx_s: float


class ZenohLink(DropCounters):
    def __init__(
        self,
        opts: ZenohOptions,
        *,
        mission: str,
        uav_id: str,
        pair_id: str | None,
        now: Callable[[], float],
        gcs_no_fly: bool = False,
    ) -> None:
        if pair_id is not None and pair_id == uav_id:
            raise ValueError(f"pair id {pair_id!r} is this UAV's own id")
        self.opts = opts
        self.mission = mission
        self.uav_id = uav_id
        self.pair_id = pair_id
        self._now = now
        self.key_track = m.key_track(mission)
        self.key_own_plan = m.key_plan(mission, uav_id)
        self.key_status = m.key_status(mission, uav_id)
        self.key_pair_plan = m.key_plan(mission, pair_id) if pair_id else None
        self.key_alive = m.key_alive_uav(mission, uav_id)
        self.key_pair_alive = m.key_alive_uav(mission, pair_id) if pair_id else None
        # the GCS's no-fly zone sets (relay-gcs no-fly), only with --gcs-no-fly
        self.key_no_fly = m.key_no_fly(mission) if gcs_no_fly else None
        self._lock = threading.Lock()
        self._tracks: list[Received] = []
        self._pair_plan: Received | None = None
        self._no_fly: Received | None = None
        self.pair_alive = False
        self.gcs_alive = False
        self._init_drops("Zenoh", log)
        self._session: Any = None
        self._decls: list[Any] = []
        self._pub_plan: Any = None
        self._pub_status: Any = None

    def __enter__(self) -> ZenohLink:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def open(self) -> None:
        self._session = open_session(self.opts)
        s = self._session
        self._decls.append(s.declare_subscriber(self.key_track, self._on_track))
        if self.key_pair_plan:
            self._decls.append(s.declare_subscriber(self.key_pair_plan, self._on_pair_plan))
        if self.key_no_fly:
            self._decls.append(s.declare_subscriber(self.key_no_fly, self._on_no_fly))
        self._pub_plan = s.declare_publisher(self.key_own_plan)
        self._pub_status = s.declare_publisher(self.key_status)
        self._decls += [self._pub_plan, self._pub_status]
        lv = s.liveliness()
        self._decls.append(lv.declare_token(self.key_alive))
        if self.key_pair_alive:
            self._decls.append(lv.declare_subscriber(self.key_pair_alive, self._on_pair_alive,
                                                     history=True))
        self._decls.append(lv.declare_subscriber(m.key_alive_gcs(self.mission),
                                                 self._on_gcs_alive, history=True))

    def close(self) -> None:
        for d in reversed(self._decls):
            try:
                d.undeclare()
            except Exception as exc:  # closing must never raise
                log.debug("undeclare failed: %s", exc)
        self._decls.clear()
        if self._session is not None:
            try:
                self._session.close()
            except Exception as exc:
                log.debug("session close failed: %s", exc)
            self._session = None


    # --- callbacks (Zenoh's threads) ------------------------------------------------------
    @staticmethod
    def _payload(sample: Any) -> bytes:
        return bytes(sample.payload.to_bytes())

    def _decode(self, what: str, decode: Callable[[bytes], Any], sample: Any) -> Any:
        """The sample's payload decoded, or None (counted per kind, ``what_kind``)."""
        try:
            return decode(self._payload(sample))
        except m.PayloadError as exc:
            self.count(f"{what}_{exc.kind}", str(exc))
        except Exception as exc:  # anything else a hostile payload might trigger
            self.count(f"{what}_error", f"{exc.__class__.__name__}: {exc}")
        return None

    def _on_track(self, sample: Any) -> None:
        msg = self._decode("track", m.decode_track, sample)
        if msg is None:
            return
        with self._lock:
            self._tracks.append(Received(msg, self._now()))
            del self._tracks[:-8]

    def _on_pair_plan(self, sample: Any) -> None:
        msg = self._decode("plan", m.decode_plan, sample)
        if msg is None:
            return
        if msg.uav_id != self.pair_id:
            self.count("plan_wrong_uav", f"plan says uav {msg.uav_id!r} on {self.pair_id}'s key")
            return
        with self._lock:
            old = self._pair_plan
            stale = old is not None and msg.stamp_s < old.msg.stamp_s
            if not stale:
                self._pair_plan = Received(msg, self._now())
        if stale:
            self.count("plan_old", quiet=True)

    def _on_no_fly(self, sample: Any) -> None:
        msg = self._decode("no_fly", m.decode_no_fly, sample)
        if msg is None:
            return
        with self._lock:
            old = self._no_fly
            if old is None or (msg.stamp_s, msg.seq) > (old.msg.stamp_s, old.msg.seq):
                self._no_fly = Received(msg, self._now())

    def _on_pair_alive(self, sample: Any) -> None:
        self.pair_alive = sample.kind == zenoh.SampleKind.PUT

    def _on_gcs_alive(self, sample: Any) -> None:
        self.gcs_alive = sample.kind == zenoh.SampleKind.PUT

    # --- the loop's side ------------------------------------------------------------------
    def take_tracks(self) -> list[Received]:
        """Tracks received since the last call, oldest first."""
        with self._lock:
            out, self._tracks = self._tracks, []
        return out

    def pair_plan(self) -> Received | None:
        with self._lock:
            return self._pair_plan

    def no_fly_set(self) -> Received | None:
        """The newest GCS zone set received (None without one, or without --gcs-no-fly)."""
        with self._lock:
            return self._no_fly

    def publish_plan(self, msg: m.PlanMsg) -> bool:
        try:
            payload = m.encode_plan(msg)
        except ValueError as exc:  # a non-finite value: never sent, counted (never raised)
            self.count("publish_plan_invalid", str(exc))
            return False
        return self._put(self._pub_plan, payload, "publish_plan")

    def publish_status(self, msg: m.StatusMsg) -> bool:
        try:
            payload = m.encode_status(msg)
        except ValueError as exc:
            self.count("publish_status_invalid", str(exc))
            return False
        return self._put(self._pub_status, payload, "publish_status")

    def _put(self, pub: Any, payload: bytes, what: str) -> bool:
        if pub is None:
            return False
        try:
            pub.put(payload)
        except Exception as exc:  # a network hiccup must not stop the flight loop
            self.count(f"{what}_error", str(exc))
            return False
        return True
