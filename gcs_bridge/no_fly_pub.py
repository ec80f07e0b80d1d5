"""The GCS's no-fly zone set, from a zone file the operator edits (``relay-gcs no-fly``).

The file has the board's format (``companion.no_fly``). :class:`ZoneFile` re-reads it when it
changes and makes a new :class:`companion.messages.NoFlyMsg` (seq + 1, stamped with the
wall clock) only when the zones themselves changed. An edit that does not validate, or a
file that disappears, keeps the last good set in force (said, never silently lifted: to
lift the GCS's zones, leave the file empty). The command publishes the set in force
periodically, so a companion that starts late still gets it.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from companion.frames import GeoOrigin
from companion.messages import NoFlyMsg
from companion.no_fly import NoFlyError, NoFlyZones, load_no_fly


@dataclass(frozen=True, slots=True)
class Poll:
    """What one look at the file found: ``msg`` is the set in force; ``changed`` when it is a
    new set; ``error`` when the file could not be used (the set in force stays)."""

    msg: NoFlyMsg
    changed: bool = False
    error: str = ""


class ZoneFile:
    def __init__(self, path: str | Path, origin: GeoOrigin,
                 wall: Callable[[], float] = time.time) -> None:
        self.path = Path(path)
        self.origin = origin
        self._wall = wall
        self._stat: tuple[int, int] | None = None
        # the first read must succeed (NoFlyError otherwise): there is no set to keep yet
        zones = load_no_fly(self.path, origin)
        self._stat = self._stat_now()
        self.msg = NoFlyMsg(1, self._wall(), zones)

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
        self.msg = NoFlyMsg(self.msg.seq + 1, self._wall(), zones)
        return Poll(self.msg, changed=True)


def _same(a: NoFlyZones, b: NoFlyZones) -> bool:
    return a.names == b.names and a.zones == b.zones
