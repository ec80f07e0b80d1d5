from __future__ import annotations

import json

import pytest

from companion import messages as m


def _track() -> m.ConvoyTrackMsg:
    return m.ConvoyTrackMsg(
        seq=3,
        stamp_s=10.0,
        recent=(m.TrackPoint(9.0, 1.0, 2.0), m.TrackPoint(10.0, 2.0, 2.5)),
        planned=(m.TrackPoint(11.0, 3.0, 3.0),),
        source="test",
    )


def test_round_trips():
    t = _track()
    assert m.decode_track(m.encode_track(t)) == t
    p = m.PlanMsg("uav1", 1, 5.0, (m.PlanPoint(5.0, 1, 2, 3), m.PlanPoint(5.5, 2, 3, 4)))
    assert m.decode_plan(m.encode_plan(p)) == p
    s = m.StatusMsg("uav2", 4, 6.0, "engaged", position_m=(1.0, 2.0, 3.0), orbit=(0, 0, 60, 45), counters={"ticks": 3})
    assert m.decode_status(m.encode_status(s)) == s


def _mutate(**kw):
    obj = json.loads(m.encode_track(_track()))
    obj.update(kw)
    return json.dumps(obj).encode()


@pytest.mark.parametrize(
    ("payload", "kind"),
    [
        (b"\xff\xfe", "json"),
        (b"[1,2]", "json"),
        (b"{", "json"),
        (_mutate(schema="other"), "schema"),
        (_mutate(version=2), "version"),
        (_mutate(recent=[]), "field"),
        (_mutate(recent=[[1, 2]]), "field"),
        (_mutate(recent=[[2, 0, 0], [1, 0, 0]]), "time"),
        (_mutate(recent=[[1, "x", 0]]), "field"),
        (_mutate(recent=[[1, 1e300, 0]]), "field"),
        (_mutate(seq=-1), "field"),
        (_mutate(seq=True), "field"),
        (_mutate(planned=[[0.5, 0, 0]]), "time"),
        (b'{"schema": "convoy-relay/convoy-track", "version": 1, "seq": 1, "stamp_s": NaN, "recent": [[1,0,0]]}', "field"),
        (b" " * (m.MAX_PAYLOAD_BYTES + 1), "size"),
    ],
)
def test_bad_track_payloads(payload, kind):
    with pytest.raises(m.PayloadError) as ei:
        m.decode_track(payload)
    assert ei.value.kind == kind


def test_bad_status_and_plan():
    s = json.loads(m.encode_status(m.StatusMsg("u1", 1, 1.0, "engaged")))
    s["state"] = "flying"
    with pytest.raises(m.PayloadError, match="state"):
        m.decode_status(json.dumps(s))
    p = json.loads(m.encode_plan(m.PlanMsg("u1", 1, 1.0, (m.PlanPoint(1, 0, 0, 0),))))
    p["uav_id"] = "../x"
    with pytest.raises(m.PayloadError, match="uav id"):
        m.decode_plan(json.dumps(p))


def test_keys():
    assert m.key_track("demo") == "convoy-relay/demo/convoy/track"
    assert m.key_plan("demo", "uav1") == "convoy-relay/demo/uav/uav1/plan"
    with pytest.raises(ValueError):
        m.key_plan("demo", "a/b")
