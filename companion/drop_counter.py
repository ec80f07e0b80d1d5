"""Counters of dropped input, per kind, each kind logged once (then only counted).

Shared by the MAVLink telemetry decoder and the Zenoh link: a bad message is counted and
dropped, never trusted, and a flood of one kind of garbage cannot flood the log.
"""

from __future__ import annotations

import logging
import threading


class DropCounters:
    """Mixin: call ``_init_drops(name, logger)`` in ``__init__``; then ``count(kind)``."""

    counters: dict[str, int]

    def _init_drops(self, name: str, logger: logging.Logger) -> None:
        self._drops_lock = threading.Lock()
        self._drops_name = name
        self._drops_log = logger
        self.counters = {}
        self._drops_logged: set[str] = set()

    def count(self, kind: str, detail: str = "", *, quiet: bool = False) -> None:
        """Count one dropped input of ``kind``; the first of each kind is logged unless
        ``quiet`` (for expected drops such as traffic before the autopilot is known)."""
        with self._drops_lock:
            self.counters[kind] = self.counters.get(kind, 0) + 1
            first = not quiet and kind not in self._drops_logged
            if first:
                self._drops_logged.add(kind)
        if first:
            self._drops_log.warning("%s: dropped %s (%s); further ones are only counted",
                                    self._drops_name, kind, detail)

    def counters_copy(self) -> dict[str, int]:
        with self._drops_lock:
            return dict(self.counters)
