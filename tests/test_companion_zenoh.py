"""ZenohLink over real Zenoh sessions on 127.0.0.1: tracks and pair plans in, bad payloads
counted and dropped, plan/status out, liveliness of the pair."""

from __future__ import annotations

import time

from companion import messages as m
from companion.zenoh_link import ZenohLink
from companion.zenoh_session import ZenohOptions, open_session
from tests._companion_peer import free_tcp_port


def wait(pred, timeout_s=5.0):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.02)
    return False


def test_tracks_plans_status_liveliness_and_bad_payloads():
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    mission = "ztest"
    got_status: list[m.StatusMsg] = []
    got_plan: list[m.PlanMsg] = []
    with open_session(ZenohOptions(mode="peer", listen=(ep,))) as gcs:
        gcs.declare_subscriber(m.key_status(mission, "uav1"),
                               lambda s: got_status.append(m.decode_status(s.payload.to_bytes())))
        gcs.declare_subscriber(m.key_plan(mission, "uav1"),
                               lambda s: got_plan.append(m.decode_plan(s.payload.to_bytes())))
        with ZenohLink(ZenohOptions(mode="peer", connect=(ep,)), mission=mission,
                       uav_id="uav1", pair_id="uav2", now=time.monotonic) as zl:
            assert not zl.pair_alive
            track = m.ConvoyTrackMsg(1, 1.0, (m.TrackPoint(1.0, 2.0, 3.0),))

            def put_until_seen():
                gcs.put(m.key_track(mission), m.encode_track(track))
                time.sleep(0.05)
                return bool(zl.take_tracks())

            assert wait(put_until_seen)
            bad = [b"not json", b'{"schema":"convoy-relay/convoy-track","version":99}',
                   m.encode_plan(m.PlanMsg("uav1", 1, 1.0, (m.PlanPoint(1, 0, 0, 0),)))]
            for b in bad:
                gcs.put(m.key_track(mission), b)
            gcs.put(m.key_track(mission), m.encode_track(track))
            assert wait(lambda: sum(zl.counters_copy().values()) >= 3)
            c = zl.counters_copy()
            assert c["track_json"] == 1 and c["track_version"] == 1 and c["track_schema"] == 1
            seen: list = []  # the good one got through (it may land just after the bad ones)
            assert wait(lambda: seen.extend(zl.take_tracks()) or any(r.msg == track for r in seen))
            # the pair: a plan on its key, then one claiming to be someone else
            plan = m.PlanMsg("uav2", 3, 5.0, tuple(m.PlanPoint(5 + k, k, 0, 80) for k in range(3)))
            gcs.put(m.key_plan(mission, "uav2"), m.encode_plan(plan))
            assert wait(lambda: zl.pair_plan() is not None)
            assert zl.pair_plan().msg == plan
            gcs.put(m.key_plan(mission, "uav2"), m.encode_plan(
                m.PlanMsg("uav9", 4, 6.0, plan.points)))
            assert wait(lambda: zl.counters_copy().get("plan_wrong_uav") == 1)
            assert zl.pair_plan().msg == plan
            token = gcs.liveliness().declare_token(m.key_alive_uav(mission, "uav2"))
            assert wait(lambda: zl.pair_alive)
            token.undeclare()
            assert wait(lambda: not zl.pair_alive)
            # out
            assert wait(lambda: zl.publish_status(m.StatusMsg("uav1", 1, 1.0, "engaged"))
                        and bool(got_status))
            zl.publish_plan(plan.__class__("uav1", 1, 1.0, plan.points))
            assert wait(lambda: bool(got_plan))
            assert got_status[0].state == "engaged" and got_plan[0].uav_id == "uav1"
            # our own token is visible to the GCS
            replies = list(gcs.liveliness().get(m.key_alive_uav(mission, "uav1")))
            assert replies
