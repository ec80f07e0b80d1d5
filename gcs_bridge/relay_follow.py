"""The relay loiter point against the GCS's live no-fly zone sets (``relay-gcs relay-point
--publish --gcs-no-fly``).

The relay UAV has no companion: its autopilot flies the loiter circle it was given, so a zone
that the operator adds during the mission (``relay-gcs no-fly``) must move the circle, or
nobody will. This module decides; the command does the I/O:

- :func:`circle_clearance` is how far a loiter circle keeps from the nearest zone (as given,
  not grown), and which zone that is;
- :class:`RelayZoneWatch` keeps the zones in force (the command's own ``--no-fly`` file plus
  the newest GCS set by (stamp, seq), the companions' rule, ``companion.no_fly_live``) and
  says, for each newer set, whether the circle published still clears every zone by
  ``[companion] no_fly_margin_m``, the margin the search keeps (``find_relay_point``).

A circle that still clears the zones stays where it is, also when a set lifts zones: moving
the relay UAV costs coverage while it flies over, and a better point after a lift is one
restart of the command away. No I/O here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from companion.messages import NoFlyMsg
from companion.no_fly import MAX_ZONES, NoFlyZones
from companion.no_fly_live import LiveZones, Offer


@dataclass(frozen=True, slots=True)
class Clearance:
    """The loiter circle's smallest horizontal distance to a zone's edge (negative: the
    circle crosses it), and that zone's name; ``inf`` and "" with no zones."""

    clearance_m: float
    zone: str

    def clears(self, margin_m: float) -> bool:
        return self.clearance_m >= margin_m


def circle_clearance(x_m: float, y_m: float, radius_m: float, zones: NoFlyZones) -> Clearance:
    best = Clearance(math.inf, "")
    for name, z in zip(zones.names, zones.zones, strict=True):
        c = math.hypot(x_m - z.centre_x_m, y_m - z.centre_y_m) - radius_m - z.radius_m
        if c < best.clearance_m:
            best = Clearance(c, name)
    return best


@dataclass(frozen=True, slots=True)
class SetCheck:
    """A newer GCS set applied, and the published circle against the zones now in force."""

    seq: int
    zones: NoFlyZones
    clearance: Clearance
    clear: bool  # the circle keeps at least the margin from every zone: it stays


@dataclass(slots=True)
class RelayZoneWatch:
    board: NoFlyZones  # the command's own --no-fly file (may be empty)
    margin_m: float
    _live: LiveZones = field(init=False)

    def __post_init__(self) -> None:
        # every set decode_no_fly passes has at most MAX_ZONES zones: the relay refuses none
        self._live = LiveZones(self.board, slots=len(self.board.zones) + MAX_ZONES)

    @property
    def zones(self) -> NoFlyZones:
        return self._live.zones

    @property
    def gcs_seq(self) -> int:
        return self._live.gcs_seq

    def check(self, x_m: float, y_m: float, radius_m: float) -> SetCheck:
        """The circle against the zones in force now."""
        c = circle_clearance(x_m, y_m, radius_m, self.zones)
        return SetCheck(self.gcs_seq, self.zones, c, c.clears(self.margin_m))

    def offer(self, msg: NoFlyMsg, x_m: float, y_m: float, radius_m: float) -> SetCheck | None:
        """None for a set that is not newer than the one in force (a repeat, a late one)."""
        if self._live.offer(msg) is not Offer.APPLIED:
            return None
        return self.check(x_m, y_m, radius_m)
