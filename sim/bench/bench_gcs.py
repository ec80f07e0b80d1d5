"""GCS bridge figures: convoy-track latency over Zenoh (loopback TCP, two sessions), and the
intermediate relay on the paper's three cases: how often the whole chain GCS - relay - UAV -
convoy is connected (ideal flight on the desired orbits; exact LOS and range).

The figure depends on where the GCS stands, so it is given for two bases, each used for all
three drives: ``GCS_SIM`` (the south-west corner of the default map, 10 m mast, as in
sim.mission) and ``GCS_SOUTH`` (a street on the south edge of the map, nearer Cases 2 and 3).
"""

from __future__ import annotations

import socket
import statistics
import threading
import time
from typing import Any

GCS_SIM = (20.0, 30.0, 10.0)  # the same as sim.mission.MissionConfig.gcs_xyz
GCS_SOUTH = (530.0, 60.0, 10.0)


def _track_latency(n: int) -> dict[str, float]:
    from companion import messages as m
    from companion.zenoh_session import ZenohOptions, open_session

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        ep = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    lat: list[float] = []
    got = threading.Event()
    sent_at = [0.0]
    with open_session(ZenohOptions(mode="peer", listen=(ep,))) as a, open_session(
        ZenohOptions(mode="peer", connect=(ep,))
    ) as b:
        def on(sample: Any) -> None:
            m.decode_track(sample.payload.to_bytes())
            lat.append(time.perf_counter() - sent_at[0])
            got.set()

        b.declare_subscriber(m.key_track("bench"), on)
        recent = tuple(m.TrackPoint(float(i) * 0.5, float(i), 0.0) for i in range(20))
        planned = tuple(m.TrackPoint(10.0 + i * 0.5, 20.0 + i, 0.0) for i in range(40))
        pub = a.declare_publisher(m.key_track("bench"))
        for _ in range(100):  # link up
            got.clear()
            pub.put(m.encode_track(m.ConvoyTrackMsg(1, 0.0, recent, planned)))
            if got.wait(0.05):
                break
        lat.clear()
        t_enc: list[float] = []
        for i in range(n):
            got.clear()
            t0 = time.perf_counter()
            payload = m.encode_track(m.ConvoyTrackMsg(i + 2, 0.0, recent, planned))
            t_enc.append(time.perf_counter() - t0)
            sent_at[0] = time.perf_counter()
            pub.put(payload)
            got.wait(1.0)
        pub.undeclare()  # type: ignore[no-untyped-call]
    return {"latency_ms": 1e3 * statistics.median(lat), "latency_p95_ms": 1e3 * sorted(lat)[int(0.95 * len(lat)) - 1],
            "encode_us": 1e6 * statistics.median(t_enc), "bytes": float(len(payload))}


def _relay_cases(step_s: float) -> tuple[list[list[Any]], dict[str, Any]]:
    from companion.params import load_default_params
    from gcs_bridge import routes
    from gcs_bridge.relay_point import chain_connectivity, find_relay_point, follower_orbits
    from gcs_bridge.urban import load_default_map

    umap, params = load_default_map(), load_default_params()
    rows: list[list[Any]] = []
    out: dict[str, Any] = {}
    for case in ("case1", "case2", "case3"):
        if case not in routes.builtin_routes():
            rows.append([f"{case}: route", "missing", ""])
            continue
        route = routes.builtin_route(case)
        orbits = follower_orbits(umap, route, params, step_s)
        for tag, gcs in (("GCS sim", GCS_SIM), ("GCS south", GCS_SOUTH)):
            t0 = time.perf_counter()
            rp = find_relay_point(umap, gcs, orbits, params, route_name=case)
            t_search = time.perf_counter() - t0
            st = chain_connectivity(umap, gcs, orbits, params, rp)
            out[f"{case}/{tag}"] = {"gcs_xyz": list(gcs), "relay_point": rp.as_dict(),
                                    "chain": st.as_dict(), "search_s": t_search}
            p = f"{case}, {tag} {gcs[:2]}"
            rows += [
                [f"{p}: relay point (x, y, h)", f"({rp.x_m:.0f}, {rp.y_m:.0f}, {rp.height_m:.0f})", "m"],
                [f"{p}: chain connected with the relay", round(100 * st.connected_with_relay, 1), "%"],
                [f"{p}: ... with the paper's midpoint relay", round(100 * st.connected_midpoint_relay, 1), "%"],
                [f"{p}: ... with no relay", round(100 * st.connected_direct, 1), "%"],
                [f"{p}: relay search time", round(t_search, 2), "s"],
            ]
    return rows, out


def run(quick: bool) -> dict[str, Any]:
    lat = _track_latency(50 if quick else 400)
    rows, cases = _relay_cases(2.0 if quick else 0.5)
    table = [
        ["track put -> decoded callback (loopback TCP), median", round(lat["latency_ms"], 3), "ms"],
        ["track put -> decoded callback, p95", round(lat["latency_p95_ms"], 3), "ms"],
        ["track encode (20 recent + 40 planned points)", round(lat["encode_us"], 1), "us"],
        ["track payload size", int(lat["bytes"]), "bytes"],
        *rows,
    ]
    return {"table": table, "track": lat, "cases": cases}
