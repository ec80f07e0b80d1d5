"""The monitor's two edges: a Zenoh feed into :class:`MonitorState`, and a small HTTP server
(stdlib ``http.server``) serving the self-contained page and its JSON on localhost.

Routes: ``/`` the page, ``/static/<file>`` its JS/CSS (shipped in the package, no CDN),
``/api/map`` the buildings, ``/api/state`` the live state (polled by the page twice a second).
The monitor only listens to Zenoh; it never talks MAVLink to the UAVs.
"""

from __future__ import annotations

import json
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

from companion import messages as m
from gcs_bridge.monitor.state import MonitorState

STATIC = Path(__file__).resolve().parent / "static"
_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
          ".css": "text/css; charset=utf-8"}


def map_json(umap: Any) -> bytes:
    """Buildings as {bounds, buildings: [{h, rings: [[[x, y], ...], ...]}]} (0.1 m)."""
    out = []
    for b in umap.buildings:
        polys = list(getattr(b.polygon, "geoms", [b.polygon]))
        rings = []
        for poly in polys:
            rings.append([[round(x, 1), round(y, 1)] for x, y in poly.exterior.coords])
            rings.extend([[round(x, 1), round(y, 1)] for x, y in r.coords] for r in poly.interiors)
        out.append({"h": round(float(b.height_m), 1), "rings": rings})
    o = umap.origin
    doc = {"bounds": [float(v) for v in umap.bounds], "max_height_m": float(umap.max_height_m),
           "origin": None if o is None else [o.lat_deg, o.lon_deg, o.alt_m],
           "map_hash": umap.map_hash, "source": Path(str(umap.source)).name, "buildings": out}
    return json.dumps(doc, separators=(",", ":")).encode("utf-8")


class ZenohFeed:
    """Subscribes the state to track, status, plan, relay point and liveliness."""

    def __init__(self, session: Any, mission: str, state: MonitorState) -> None:
        from gcs_bridge.relay_point import key_relay_point

        base = f"{m.PREFIX}/{mission}"
        self._subs = [
            session.declare_subscriber(m.key_track(mission),
                                       lambda s: state.on_track(s.payload.to_bytes())),
            session.declare_subscriber(m.key_all_status(mission),
                                       lambda s: state.on_status(str(s.key_expr), s.payload.to_bytes())),
            session.declare_subscriber(f"{base}/uav/*/plan",
                                       lambda s: state.on_plan(str(s.key_expr), s.payload.to_bytes())),
            session.declare_subscriber(key_relay_point(mission),
                                       lambda s: state.on_relay_point(s.payload.to_bytes())),
            session.declare_subscriber(m.key_no_fly(mission),
                                       lambda s: state.on_no_fly(s.payload.to_bytes())),
            session.liveliness().declare_subscriber(
                f"{base}/alive/**",
                lambda s: state.on_liveliness(str(s.key_expr), str(s.kind).endswith("PUT")),
                history=True),
        ]

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


class MonitorServer:
    """``with MonitorServer(state, map_bytes, port=0) as srv: srv.url``."""

    def __init__(self, state: MonitorState, map_bytes: bytes, host: str = "127.0.0.1",
                 port: int = 8765, title: str = "convoy-relay monitor") -> None:
        self.state = state
        self.map_bytes = map_bytes
        self.title = title
        handler = _make_handler(self)
        self.httpd = ThreadingHTTPServer((host, port), handler)
        self.httpd.daemon_threads = True
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        host, port = self.httpd.server_address[:2]
        return f"http://{host!s}:{port}/"

    def start(self) -> MonitorServer:
        self._thread = threading.Thread(target=self.httpd.serve_forever, name="monitor-http",
                                        kwargs={"poll_interval": 0.2}, daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        if self._thread is not None:
            self.httpd.shutdown()
            self._thread.join(5.0)
        self.httpd.server_close()

    def __enter__(self) -> MonitorServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()


def _make_handler(srv: MonitorServer) -> type[BaseHTTPRequestHandler]:
    class Handler(BaseHTTPRequestHandler):
        server_version = "convoy-relay-monitor"

        def log_message(self, format: str, *args: Any) -> None:  # quiet
            return None

        def _send(self, code: int, body: bytes, ctype: str) -> None:
            self.send_response(code)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            self.wfile.write(body)

        def do_GET(self) -> None:
            path = self.path.split("?", 1)[0]
            if path in ("/", "/index.html"):
                page = (STATIC / "index.html").read_text(encoding="utf-8")
                self._send(200, page.replace("{{TITLE}}", srv.title).encode(), _TYPES[".html"])
            elif path == "/api/state":
                try:
                    body = srv.state.snapshot_json()
                except Exception as exc:  # never take the page down; say what failed
                    srv.state.bad["snapshot/error"] += 1
                    msg = json.dumps({"error": f"{type(exc).__name__}: {exc}"[:300]}).encode()
                    self._send(500, msg, "application/json")
                    return
                self._send(200, body, "application/json")
            elif path == "/api/map":
                self._send(200, srv.map_bytes, "application/json")
            elif path.startswith("/static/"):
                name = path[len("/static/"):]
                f = STATIC / name
                if "/" in name or f.suffix not in _TYPES or not f.is_file():
                    self._send(404, b"not found", "text/plain")
                else:
                    self._send(200, f.read_bytes(), _TYPES[f.suffix])
            else:
                self._send(404, b"not found", "text/plain")

    return Handler
