"""A picture of the operator monitor during a mission (headless Debian chromium, driven by
Playwright), for the README and for reports. Optional: without chromium or playwright it
says why and does nothing."""

from __future__ import annotations

import os
import shutil
import threading
from pathlib import Path

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]


def available() -> str | None:
    """None if screenshots can be taken, else the reason why not."""
    if not (os.path.exists(CHROMIUM) or shutil.which("chromium")):
        return "Debian chromium is not installed (make system-deps, as root)"
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "the playwright python package is not installed"
    return None


def screenshot(url: str, path: Path, width: int = 1400, height: int = 900,
               settle_s: float = 3.0) -> None:
    """Load ``url``, let it draw and update for ``settle_s``, save a PNG at ``path``."""
    from playwright.sync_api import sync_playwright

    exe = CHROMIUM if os.path.exists(CHROMIUM) else str(shutil.which("chromium"))
    path.parent.mkdir(parents=True, exist_ok=True)
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=exe, args=ARGS, headless=True)
        try:
            page = browser.new_page(viewport={"width": width, "height": height})
            page.goto(url, wait_until="load", timeout=20000)
            page.wait_for_timeout(int(settle_s * 1000))
            page.screenshot(path=str(path), full_page=False)
        finally:
            browser.close()


class ShotThread:
    """Take the screenshot in a thread so the mission loop keeps running."""

    def __init__(self, url: str, path: Path) -> None:
        self.error: str | None = None
        self.done = threading.Event()
        self._t = threading.Thread(target=self._run, args=(url, path), daemon=True,
                                   name="monitor-shot")
        self._t.start()

    def _run(self, url: str, path: Path) -> None:
        try:
            screenshot(url, path)
        except Exception as exc:  # a picture must never fail the mission
            self.error = f"{exc.__class__.__name__}: {exc}"
        finally:
            self.done.set()

    def join(self, timeout_s: float = 30.0) -> None:
        self._t.join(timeout_s)
