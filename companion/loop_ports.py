"""The loop's ports and counters: what :class:`companion.loop.Companion` needs of the MAVLink
link and the Zenoh bus (small protocols, so tests can drive the loop with fakes at the
boundary), its counters, and small pure helpers."""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from companion import messages as m
from companion.datatypes import Orbit, OrbitLookup, VehicleState


class VehicleLink(Protocol):
    """What the loop needs of :class:`companion.mavlink_link.MavlinkLink`."""

    system_status: int  # MAV_STATE_* in the companion's own heartbeat

    @property
    def autopilot(self) -> str: ...

    @property
    def counters(self) -> dict[str, int]: ...

    def silent(self) -> bool: ...

    def state(self) -> VehicleState | None: ...

    def statustext(self, severity: int, text: str) -> bool: ...

    def named_value_float(self, name: str, value: float) -> bool: ...


class Bus(Protocol):
    """What the loop needs of :class:`companion.zenoh_link.ZenohLink`."""

    pair_alive: bool

    def take_tracks(self) -> list[Any]: ...

    def pair_plan(self) -> Any: ...

    def no_fly_set(self) -> Any: ...

    def publish_plan(self, msg: m.PlanMsg) -> bool: ...

    def publish_status(self, msg: m.StatusMsg) -> bool: ...

    def counters_copy(self) -> dict[str, int]: ...


@dataclass(slots=True)
class LoopCounters:
    ticks: int = 0
    overruns: int = 0
    missed_ticks: int = 0
    commands: int = 0
    refused: int = 0
    track_rejected: dict[str, int] = field(default_factory=dict)
    guidance_status: dict[str, int] = field(default_factory=dict)
    guidance_errors: int = 0
    lookup_errors: int = 0
    hand_backs: int = 0
    releases: int = 0
    no_fly_inside: int = 0  # ticks with the UAV inside a no-fly zone
    loiter_zone_held: int = 0  # autopilot loiters given the last clear orbit: the current crosses a zone
    zones_flown: int = 0  # no-fly zones in force (the file's, plus the GCS set's)
    zones_gcs_seq: int = 0  # the GCS zone set in force (0: none)
    zones_gcs_bad: int = 0  # newer GCS zone sets refused (more zones than NMPC slots)
    guided_loiter: dict[str, int] = field(default_factory=dict)  # ArduPlane keep_loiter counts
    tick_cost_s: deque[float] = field(default_factory=lambda: deque(maxlen=20000))

    def flat(self) -> dict[str, int]:
        out = {"ticks": self.ticks, "overruns": self.overruns, "missed_ticks": self.missed_ticks,
               "commands": self.commands, "refused": self.refused,
               "guidance_errors": self.guidance_errors, "lookup_errors": self.lookup_errors,
               "hand_backs": self.hand_backs,
               "releases": self.releases, "no_fly_inside": self.no_fly_inside,
               "loiter_zone_held": self.loiter_zone_held, "zones_flown": self.zones_flown,
               "zones_gcs_seq": self.zones_gcs_seq, "zones_gcs_bad": self.zones_gcs_bad}
        out.update({f"track_{k}": v for k, v in self.track_rejected.items()})
        out.update({f"guidance_{k}": v for k, v in self.guidance_status.items()})
        out.update({f"loiter_{k}": v for k, v in self.guided_loiter.items()})
        return out


def in_orbit_tube(x: float, y: float, z: float, cx: float, cy: float, h: float, r_d: float) -> bool:
    """Within the orbit tube: |r - r_d| <= r_d / 2 and no more than 10 m under the orbit (what
    the board knows of the feasible area is its orbit)."""
    if not all(math.isfinite(v) for v in (x, y, z, cx, cy, h)):
        return False
    return abs(math.hypot(x - cx, y - cy) - r_d) <= 0.5 * r_d and z >= h - 10.0


def json_safe(x: Any) -> Any:
    """JSON-safe: non-finite floats become null (a NaN command is logged, not a crash)."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: json_safe(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [json_safe(v) for v in x]
    return x


def fixed_lookup(o: Orbit, n: int) -> OrbitLookup:
    return OrbitLookup(
        centre_xy_m=np.tile([o.centre_x_m, o.centre_y_m], (n, 1)).astype(float),
        height_m=np.full(n, o.height_m),
        std_m=np.zeros(n),
        valid=np.ones(n, dtype=bool),
    )
