"""The no-fly zones a companion flies: its board's file, plus the latest set the GCS published.

``relay-companion run --gcs-no-fly`` takes zone sets from the GCS (``relay-gcs no-fly``,
:class:`companion.messages.NoFlyMsg`) on top of ``--no-fly FILE``. The file is the board's
own, permanent set; a GCS set adds zones (named ``gcs:NAME``) and replaces the GCS set
before it, an empty one lifts them. Which set is newest is decided by (stamp_s, seq), so a
repeated or late set changes nothing. A set that would give the guidance more zones than it
was built for (its NMPC zone slots) is refused whole and the zones flown stay as they were.

No I/O here: the loop offers what its bus received and applies what this says.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from companion.messages import NoFlyMsg
from companion.no_fly import NoFlyZones

GCS_PREFIX = "gcs:"


class Offer(enum.Enum):
    APPLIED = "applied"  # a newer set: the zones flown changed (or were confirmed)
    SAME = "same"  # the set in force, or an older one: nothing to do
    TOO_MANY = "too_many"  # newer, but more zones than the guidance has slots: refused


@dataclass(slots=True)
class LiveZones:
    board: NoFlyZones
    slots: int  # how many zones the guidance takes at most (its NMPC's zone slots)
    current: NoFlyZones | None = None
    gcs_seq: int = 0  # the GCS set in force (0: none yet)
    gcs_stamp_s: float = float("-inf")
    refused: int = 0  # newer GCS sets refused (too many zones)
    _last_refused: tuple[float, int] | None = None

    def __post_init__(self) -> None:
        if self.slots < len(self.board.zones):
            raise ValueError(f"{len(self.board.zones)} board zones but {self.slots} slots")
        if self.current is None:
            self.current = self.board

    @property
    def zones(self) -> NoFlyZones:
        assert self.current is not None  # set in __post_init__
        return self.current

    def offer(self, msg: NoFlyMsg) -> Offer:
        key = (msg.stamp_s, msg.seq)
        if key <= (self.gcs_stamp_s, self.gcs_seq) or key == self._last_refused:
            return Offer.SAME
        n = len(self.board.zones) + len(msg.zones.zones)
        if n > self.slots:
            self._last_refused = key
            self.refused += 1
            return Offer.TOO_MANY
        self.gcs_stamp_s, self.gcs_seq = key
        self.current = self.board.plus(msg.zones, GCS_PREFIX,
                                       f"{self.board.path or 'no file'} + GCS set {msg.seq}")
        return Offer.APPLIED
