"""The GCS's no-fly zone set, from a zone file the operator edits (``relay-gcs no-fly``).

The file has the board's format (``companion.no_fly``). :class:`ZoneFile` re-reads it when it
changes and makes a new :class:`companion.messages.NoFlyMsg` (seq + 1, stamped with the
wall clock) only when the zones themselves changed. An edit that does not validate, or a
file that disappears, keeps the last good set in force (said, never silently lifted: to
lift the GCS's zones, leave the file empty). The command publishes the set in force
periodically, so a companion that starts late still gets it.

Receivers keep the set with the largest (stamp, seq), so the stamps must never go back. Each
new stamp is at least 1 ms past the last one, also when the wall clock steps back in flight;
and the last set's (stamp, seq) is kept in a small state file beside the zone file
(``.NAME.last-set.json``), so a restarted command continues the numbering and stamps past the
sets the companions already hold, whatever the clock says. A state file that cannot be read
or written is said once (``note``) and the wall clock alone orders the sets, as before.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from companion.frames import GeoOrigin
from companion.messages import NoFlyMsg
from companion.no_fly import NoFlyError, NoFlyZones, load_no_fly
from gcs_bridge.atomic import write_atomic


@dataclass(frozen=True, slots=True)
class Poll:
    """What one look at the file found: ``msg`` is the set in force; ``changed`` when it is a
    new set; ``error`` when the file could not be used (the set in force stays)."""

    msg: NoFlyMsg
    changed: bool = False
    error: str = ""


STAMP_STEP_S = 0.001  # a new set's stamp is at least this much past the last one


def default_state_path(zone_file: str | Path) -> Path:
    p = Path(zone_file)
    return p.with_name(f".{p.name}.last-set.json")


class ZoneFile:
    def __init__(self, path: str | Path, origin: GeoOrigin,
                 wall: Callable[[], float] = time.time, state: Path | None = None) -> None:
        self.path = Path(path)
        self.origin = origin
        self._wall = wall
        self._state = state
        self.note = ""  # a problem with the state file, said once by the command
        self._stat: tuple[int, int] | None = None
        # the first read must succeed (NoFlyError otherwise): there is no set to keep yet
        zones = load_no_fly(self.path, origin)
        self._stat = self._stat_now()
        last_stamp, last_seq = self._load_state()
        self.msg = NoFlyMsg(last_seq + 1, max(self._wall(), last_stamp + STAMP_STEP_S), zones)
        self._save_state()

    def _load_state(self) -> tuple[float, int]:
        if self._state is None or not self._state.exists():
            return -math.inf, 0
        try:
            doc = json.loads(self._state.read_text())
            stamp, seq = doc["stamp_s"], doc["seq"]
            if (isinstance(stamp, bool) or not isinstance(stamp, int | float)
                    or not math.isfinite(stamp) or isinstance(seq, bool)
                    or not isinstance(seq, int) or not 0 <= seq < 2**53):
                raise ValueError("stamp_s and seq must be a finite number and a whole number")
        except (OSError, ValueError, KeyError, TypeError) as exc:
            self.note = (f"{self._state}: unusable ({exc}); numbering from set 1 on the wall "
                         f"clock")
            return -math.inf, 0
        return float(stamp), seq

    def _save_state(self) -> None:
        if self._state is None:
            return
        try:
            write_atomic(self._state, json.dumps({"stamp_s": self.msg.stamp_s,
                                                  "seq": self.msg.seq}) + "\n")
        except OSError as exc:
            if not self.note:
                self.note = (f"{self._state}: cannot be written ({exc.strerror or exc}); a "
                             f"restart numbers from set 1 on the wall clock")

    def _stat_now(self) -> tuple[int, int] | None:
        try:
            st = os.stat(self.path)
        except OSError:
            return None
        return (st.st_mtime_ns, st.st_size)

    def poll(self) -> Poll:
        st = self._stat_now()
        if st == self._stat:
            return Poll(self.msg)
        self._stat = st
        if st is None:
            return Poll(self.msg, error=f"{self.path}: gone; set {self.msg.seq} stays in force "
                                          "(an empty file lifts the zones)")
        try:
            zones = load_no_fly(self.path, self.origin)
        except NoFlyError as exc:
            return Poll(self.msg, error=f"{exc}; set {self.msg.seq} stays in force")
        if _same(zones, self.msg.zones):
            return Poll(self.msg)
        self.msg = NoFlyMsg(self.msg.seq + 1,
                            max(self._wall(), self.msg.stamp_s + STAMP_STEP_S), zones)
        self._save_state()
        return Poll(self.msg, changed=True)


def _same(a: NoFlyZones, b: NoFlyZones) -> bool:
    return a.names == b.names and a.zones == b.zones
