"""A 10 s loss of the convoy track over REAL Zenoh (two sessions on 127.0.0.1): the
companion's own ZenohLink receives the GCS's track every tick, then nothing for 10 s of
(ManualClock) time, then the track again. Asserted per tick: ENGAGED while fresh,
predicting up to track_predict_s (DEGRADED 'track_stale'), then HOLDING the last orbit (still commanding it, never
handing back before track_hold_s), and ENGAGED again as soon as the track is back."""

from __future__ import annotations

import io
import json
import socket
import time

from companion import messages as m
from companion.adapters import make_adapter
from companion.clock import ManualClock
from companion.datatypes import VehicleState
from companion.loop import Companion
from companion.lvfg import Lvfg
from companion.supervisor import State
from companion.zenoh_link import ZenohLink
from companion.zenoh_session import ZenohOptions, open_session
from tests._companion_peer import ORIGIN
from tests.test_companion_loop import FakeLink, Orbits


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_ten_second_track_loss_holds_then_reengages(params):
    port = _port()
    clock = ManualClock(100.0)
    link = FakeLink(clock)
    link.vs = VehicleState(stamp_s=100.0, x_m=-60.0, y_m=30.0, z_m=80.0, chi_rad=1.5708,
                           gamma_rad=0.0, airspeed_m_s=20.0, mode="GUIDED", armed=True)
    zl = ZenohLink(ZenohOptions(mode="peer", listen=(f"tcp/127.0.0.1:{port}",)),
                   mission="demo", uav_id="uav1", pair_id=None, now=clock.now)
    log = io.StringIO()
    tick_s = params.companion.tick_s
    with zl, open_session(ZenohOptions(mode="peer", connect=(f"tcp/127.0.0.1:{port}",))) as gcs:
        pub = gcs.declare_publisher(m.key_track("demo"))
        comp = Companion(params, uav_id="uav1", orbits=Orbits(), guidance=Lvfg(params),
                         fallback=Lvfg(params), link=link, bus=zl, clock=clock, log_file=log,
                         expect_pair=False,
                         make_adapter=lambda k: make_adapter(k, link, params, ORIGIN))
        time.sleep(0.3)
        rows = []
        seq = 0
        for k in range(60):  # 30 s: 10 fresh, 10 s (20 ticks) lost, 10 fresh
            t = clock.now()
            lost = 20 <= k < 40
            if not lost:
                seq += 1
                pub.put(m.encode_track(m.ConvoyTrackMsg(seq, t, (
                    m.TrackPoint(t - 1.0, 0.0, 0.0), m.TrackPoint(t, 0.0, 0.0)))))
                end = time.monotonic() + 2.0
                while not zl._tracks and time.monotonic() < end:
                    time.sleep(0.005)
            n = len(link.calls)
            d = comp.tick()
            rows.append((k, d.state, set(d.reasons), len(link.calls) - n))
            clock.advance(tick_s)
    fresh_before = [r for r in rows if r[0] < 20]
    lost_rows = [r for r in rows if 20 <= r[0] < 40]
    back = [r for r in rows if r[0] >= 41]
    assert all(r[1] == State.ENGAGED for r in fresh_before[2:])
    predict_ticks = int(params.companion.track_predict_s / tick_s)
    # predicting first (engaged, then degraded 'track_stale'), then holding the last orbit
    # from track_predict_s on (still commanding), no hand-back before track_hold_s
    assert lost_rows[0][1] == State.ENGAGED
    pre = lost_rows[:predict_ticks]
    assert all(r[1] in (State.ENGAGED, State.DEGRADED) for r in pre)
    assert any(r[1] == State.DEGRADED and "track_stale" in r[2] for r in pre)
    assert all(r[1] == State.HOLDING for r in lost_rows[predict_ticks + 1:])
    assert all(r[3] > 0 for r in lost_rows)  # a command every tick, even while holding
    assert not any(r[1] == State.HANDED_BACK for r in rows)
    assert all(r[1] == State.ENGAGED for r in back)
    lines = [json.loads(x) for x in log.getvalue().splitlines()]
    assert len(lines) == 60 and max(x["track_age_s"] for x in lines) >= 9.5
