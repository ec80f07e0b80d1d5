"""No-fly zones that change during a SITL mission (``relay-sim mission --no-fly FILE
--no-fly-via gcs --no-fly-at T:FILE2``): the operator edits the GCS's zone file in flight.

The harness publishes its own working copy of the zone file with ``relay-gcs no-fly`` (which
re-reads it on change, as it does for an operator) and, at each scheduled route time,
replaces it whole with the next file. The companions (``--gcs-no-fly``) and the relay point
(``relay-gcs relay-point --gcs-no-fly``) get each new set over Zenoh as they would in
flight. Every file is kept in the report folder (``logs/no_fly.toml`` first, then
``logs/no_fly-at-N.toml``), and the route time each one took effect is recorded, so the
report scores each zone only from the moment it was in force (:func:`zone_segments`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from companion.frames import GeoOrigin
from companion.no_fly import NoFlyError, load_no_fly
from gcs_bridge.atomic import write_atomic

INITIAL = "no_fly.toml"
PUBLISHED = "gcs-no-fly.toml"  # the working copy relay-gcs no-fly publishes


def parse_no_fly_at(text: str) -> tuple[float, str]:
    """``T:FILE`` (route seconds, zone file) -> (T, FILE); ValueError when malformed."""
    at, sep, path = text.partition(":")
    try:
        t = float(at)
    except ValueError:
        t = float("nan")
    if not sep or not path or not t >= 0.0 or t == float("inf"):
        raise ValueError(f"--no-fly-at {text!r}: expected T:FILE with T >= 0 route seconds, "
                         f"e.g. 10:params/no-fly-case1.toml")
    return t, path


def check_schedule(schedule: tuple[tuple[float, str], ...], origin: GeoOrigin | None,
                   duration_s: float) -> None:
    """Strictly increasing times within the mission, every file a valid zone file."""
    last = -1.0
    for t, path in schedule:
        if t <= last:
            raise ValueError(f"--no-fly-at times must increase: {t:g} s after {last:g} s")
        if t >= duration_s:
            raise ValueError(f"--no-fly-at {t:g} s is not before the mission's end "
                             f"({duration_s:g} s)")
        try:
            load_no_fly(path, origin)
        except NoFlyError as exc:
            raise ValueError(f"--no-fly-at {exc}") from None
        last = t


@dataclass(slots=True)
class ZoneSchedule:
    """The working copy, the files still to come, and when each one took effect."""

    logs_dir: Path
    pending: list[tuple[float, str]]
    applied: list[tuple[float, str]] = field(default_factory=list)  # (route s, logs/...)

    @staticmethod
    def start(logs_dir: Path, initial: Path, schedule: tuple[tuple[float, str], ...]) -> ZoneSchedule:
        kept = logs_dir / INITIAL
        kept.write_bytes(initial.read_bytes())
        _replace(logs_dir / PUBLISHED, kept.read_bytes())
        return ZoneSchedule(logs_dir, list(schedule), [(0.0, f"logs/{INITIAL}")])

    @property
    def published(self) -> Path:
        return self.logs_dir / PUBLISHED

    def poll(self, route_t_s: float) -> list[str]:
        """Apply every change that is due; what to tell the user, one line each."""
        said = []
        while self.pending and route_t_s >= self.pending[0][0]:
            at, src = self.pending.pop(0)
            n = len(self.applied)
            copy = self.logs_dir / f"no_fly-at-{n}.toml"
            copy.write_bytes(Path(src).read_bytes())
            _replace(self.published, copy.read_bytes())
            self.applied.append((route_t_s, f"logs/{copy.name}"))
            said.append(f"t={route_t_s:.1f} s: the GCS's zone file is now {src} (scheduled at "
                        f"{at:g} s; relay-gcs no-fly publishes it as the next set)")
        return said


def _replace(path: Path, data: bytes) -> None:
    """Replace the file whole, with a new modification time (relay-gcs no-fly polls it)."""
    write_atomic(path, data)
    st = os.stat(path)
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000))


def zone_segments(out_dir: Path, schedule: list[tuple[float, str]], origin: GeoOrigin,
                  end_s: float) -> list[tuple[float, float, tuple[Any, ...]]]:
    """(from route s, to route s, zones in force) for each file of the mission, in order."""
    segs = []
    for i, (t, rel) in enumerate(schedule):
        nxt = schedule[i + 1][0] if i + 1 < len(schedule) else end_s
        segs.append((t, nxt, load_no_fly(out_dir / rel, origin).zones))
    return segs
