"""systemd notification (``sd_notify``) with nothing but the standard library.

Under systemd with ``Type=notify`` and ``WatchdogSec=``, the service manager sets
``NOTIFY_SOCKET`` (an AF_UNIX datagram socket; a leading ``@`` means the abstract namespace)
and ``WATCHDOG_USEC`` (and ``WATCHDOG_PID``). The companion says ``READY=1`` once its links
are up and its solver is built, ``WATCHDOG=1`` once per *completed* 2 Hz tick, a one-line
``STATUS=...`` for ``systemctl status``, and ``STOPPING=1`` on the way out. If the loop hangs,
the pets stop and systemd kills and restarts the service (``Restart=on-failure``).

Outside systemd (no ``NOTIFY_SOCKET``) every call is a cheap no-op, so the same loop runs
unchanged in tests, SITL and on a bench. A failed send never raises into the flight loop: it
is counted in :attr:`Watchdog.send_errors`.

Use::

    with Watchdog.from_environ() as wd:
        ... open links, build the solver ...
        wd.ready("flying: uav1")
        while running:
            tick()
            wd.tick()               # once per completed tick
        wd.stopping()
"""

from __future__ import annotations

import os
import socket
from collections.abc import Mapping
from types import TracebackType

MAX_STATUS_CHARS = 200


def _sanitize(text: str) -> str:
    """One line, printable, bounded: STATUS is shown verbatim by ``systemctl status``."""
    one = " ".join(str(text).split())
    return one[:MAX_STATUS_CHARS]


def _socket_address(raw: str) -> str | None:
    """``NOTIFY_SOCKET`` value -> address for ``sendto`` (``@name`` is abstract), or None."""
    if not raw:
        return None
    if raw.startswith("@"):
        return "\0" + raw[1:]
    if raw.startswith("/"):
        return raw
    return None  # vsock:... and other forms are not used on a companion board


class Watchdog:
    """Sends sd_notify datagrams; a no-op when ``address`` is None."""

    def __init__(self, address: str | None, watchdog_usec: int | None = None) -> None:
        self.address = address
        self.watchdog_usec = watchdog_usec if watchdog_usec and watchdog_usec > 0 else None
        self.sent = 0
        self.send_errors = 0
        self.last_error = ""
        self._sock: socket.socket | None = None
        if address is not None:
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
            self._sock.setblocking(False)

    @classmethod
    def from_environ(cls, environ: Mapping[str, str] | None = None) -> Watchdog:
        """Read ``NOTIFY_SOCKET`` / ``WATCHDOG_USEC`` / ``WATCHDOG_PID`` (os.environ by default).

        The watchdog interval is only honoured when ``WATCHDOG_PID`` is absent or names this
        process (systemd's rule, so a child process never pets on the parent's behalf).
        """
        env = os.environ if environ is None else environ
        address = _socket_address(env.get("NOTIFY_SOCKET", ""))
        usec: int | None = None
        pid = env.get("WATCHDOG_PID", "")
        if env.get("WATCHDOG_USEC", "").isdigit() and (not pid or pid == str(os.getpid())):
            usec = int(env["WATCHDOG_USEC"])
        return cls(address, usec)

    # --- state ---------------------------------------------------------------------------
    @property
    def enabled(self) -> bool:
        """True when running under systemd's notify socket."""
        return self._sock is not None

    @property
    def watchdog_enabled(self) -> bool:
        """True when systemd expects WATCHDOG=1 pets (``WatchdogSec=`` set for this pid)."""
        return self.enabled and self.watchdog_usec is not None

    @property
    def interval_s(self) -> float | None:
        """systemd's watchdog timeout in seconds, if any (pet well within it)."""
        return None if self.watchdog_usec is None else self.watchdog_usec / 1e6

    # --- messages ------------------------------------------------------------------------
    def notify(self, *assignments: str) -> bool:
        """Send ``KEY=VALUE`` lines in one datagram. False if not sent (no-op or error)."""
        if self._sock is None or self.address is None or not assignments:
            return False
        data = "\n".join(assignments).encode("utf-8", "replace")
        try:
            self._sock.sendto(data, self.address)
        except OSError as exc:  # systemd gone, socket full: never crash the loop
            self.send_errors += 1
            self.last_error = f"{type(exc).__name__}: {exc}"
            return False
        self.sent += 1
        return True

    def ready(self, status: str | None = None) -> bool:
        """Startup finished (links up, solver built): ``READY=1`` (+ STATUS)."""
        lines = ["READY=1"] + ([f"STATUS={_sanitize(status)}"] if status else [])
        return self.notify(*lines)

    def tick(self, status: str | None = None) -> bool:
        """Call once per completed loop tick: ``WATCHDOG=1`` (+ STATUS when given)."""
        lines = ["WATCHDOG=1"] + ([f"STATUS={_sanitize(status)}"] if status else [])
        return self.notify(*lines)

    def status(self, text: str) -> bool:
        return self.notify(f"STATUS={_sanitize(text)}")

    def stopping(self, status: str | None = None) -> bool:
        lines = ["STOPPING=1"] + ([f"STATUS={_sanitize(status)}"] if status else [])
        return self.notify(*lines)

    # --- lifetime ------------------------------------------------------------------------
    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> Watchdog:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
