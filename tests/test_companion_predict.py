"""ConvoyTrack: planned path first, motion model else, staleness, rejections."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.convoy_predict import ConvoyTrack, TrackRejected
from companion.messages import ConvoyTrackMsg, TrackPoint


def straight(t_last: float, n: int = 5, v=(5.0, 0.0), planned=()) -> ConvoyTrackMsg:
    rec = tuple(TrackPoint(t_last - k, v[0] * (t_last - k), v[1] * (t_last - k))
                for k in reversed(range(n)))
    return ConvoyTrackMsg(seq=1, stamp_s=t_last, recent=rec, planned=tuple(planned))


def test_motion_model_extrapolates_the_fitted_velocity():
    tr = ConvoyTrack()
    tr.update(straight(10.0, v=(4.0, -3.0)), now_s=10.2)
    p = tr.predict([10.0, 11.0, 13.0], now_s=10.2)
    assert p.xy_m[0] == pytest.approx([40.0, -30.0])
    assert p.xy_m[2] == pytest.approx([52.0, -39.0])
    assert not p.from_plan.any()
    assert p.age_s == pytest.approx(0.2)
    assert tr.velocity_m_s == pytest.approx((4.0, -3.0))


def test_planned_path_wins_where_it_covers_and_its_last_segment_continues():
    planned = (TrackPoint(11.0, 50.0, 10.0), TrackPoint(12.0, 50.0, 20.0))  # turns north
    tr = ConvoyTrack()
    tr.update(straight(10.0, planned=planned), now_s=10.0)
    p = tr.predict([10.5, 11.5, 13.0], now_s=10.0)
    assert p.xy_m[0] == pytest.approx([50.0, 5.0])  # between last fix (50, 0) and plan
    assert p.xy_m[1] == pytest.approx([50.0, 15.0])
    assert p.xy_m[2] == pytest.approx([50.0, 30.0])  # past the plan: its last segment
    assert p.from_plan.all()


def test_extrapolation_and_speed_are_capped():
    tr = ConvoyTrack(max_speed_m_s=10.0, max_extrapolate_s=5.0)
    tr.update(straight(0.0, v=(100.0, 0.0)), now_s=0.0)  # a jump: 100 m/s is not a convoy
    assert math.hypot(*tr.velocity_m_s) == pytest.approx(10.0)
    far = tr.predict([100.0], now_s=0.0).xy_m[0]
    assert far == pytest.approx([50.0, 0.0])  # stops 5 s after the last fix


def test_single_fix_is_a_stationary_convoy_and_age_grows():
    tr = ConvoyTrack()
    assert tr.age_s(5.0) == math.inf
    with pytest.raises(LookupError):
        tr.predict([1.0], now_s=1.0)
    tr.update(ConvoyTrackMsg(1, 2.0, (TrackPoint(2.0, 7.0, 8.0),)), now_s=2.0)
    assert tr.predict([5.0], now_s=5.0).xy_m[0] == pytest.approx([7.0, 8.0])
    assert tr.age_s(9.0) == pytest.approx(7.0)
    assert tr.age_s(1.0) == 0.0  # never negative


def test_rejections():
    tr = ConvoyTrack(max_future_s=5.0)
    tr.update(straight(10.0), now_s=10.0)
    with pytest.raises(TrackRejected) as e:
        tr.update(straight(8.0), now_s=10.0)
    assert e.value.kind == "old"
    with pytest.raises(TrackRejected) as e:
        tr.update(straight(100.0), now_s=10.0)
    assert e.value.kind == "future"
    with pytest.raises(TrackRejected) as e:
        tr.update(ConvoyTrackMsg(2, 11.0, (TrackPoint(11.0, 0.0, 0.0),), fix_ok=False), 11.0)
    assert e.value.kind == "no_fix"
    assert tr.last_fix_s == 10.0  # the held track is untouched
    assert np.all(np.isfinite(tr.predict([12.0], now_s=12.0).xy_m))
