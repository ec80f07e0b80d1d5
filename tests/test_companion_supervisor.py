"""The supervisor's named states and transitions, one by one."""

from __future__ import annotations

import dataclasses

import pytest

from companion.supervisor import Observation, State, Supervisor

OK = Observation(autopilot_seen=True, link_ok=True, mode="GUIDED", in_control=True,
                 have_state=True, track_age_s=0.2, have_orbit=True, orbit_now_valid=True,
                 pair_ok=True)


def obs(**kw) -> Observation:
    return dataclasses.replace(OK, **kw)


@pytest.fixture
def sup(params):
    return Supervisor(params.companion)


def test_start_wait_engage(sup):
    assert sup.step(obs(autopilot_seen=False)).state == State.STARTING
    d = sup.step(obs(in_control=False, mode="FBWA"))
    assert d.state == State.WAITING and not d.command and "FBWA" in d.text
    d = sup.step(OK)
    assert d.state == State.ENGAGED and d.command and d.changed
    assert not sup.step(OK).changed


@pytest.mark.parametrize(
    ("kw", "reason"),
    [
        (dict(track_age_s=3.0), "track_stale"),
        (dict(pair_ok=False), "pair_missing"),
        (dict(orbit_now_valid=False), "outside_table"),
    ],
)
def test_degradations_keep_commanding(sup, kw, reason):
    sup.step(OK)
    d = sup.step(obs(**kw))
    assert d.state == State.DEGRADED and d.command and reason in d.reasons
    assert sup.step(OK).state == State.ENGAGED


def test_stale_track_predict_then_hold_then_hand_back_then_recover(sup, params):
    c = params.companion
    sup.step(OK)
    assert sup.step(obs(track_age_s=c.track_predict_s - 0.1)).state == State.DEGRADED
    d = sup.step(obs(track_age_s=c.track_predict_s + 0.1))
    assert d.state == State.HOLDING and d.command and d.hold_last_orbit
    d = sup.step(obs(track_age_s=c.track_hold_s + 0.1))
    assert d.state == State.HANDED_BACK and d.hand_back and d.release and not d.command
    d = sup.step(obs(track_age_s=c.track_hold_s + 0.6))
    assert d.state == State.HANDED_BACK and not d.hand_back  # once
    # a track that is back but not yet fresh does not re-engage
    assert sup.step(obs(track_age_s=4.0)).state == State.HANDED_BACK
    d = sup.step(obs(track_age_s=0.1))
    assert d.state == State.ENGAGED and d.command


def test_px4_hand_back_leaves_offboard_without_calling_it_a_release(sup, params):
    sup.step(OK)
    sup.step(obs(track_age_s=params.companion.track_hold_s + 1))
    d = sup.step(obs(in_control=False, mode="AUTO.LOITER", track_age_s=99.0))
    assert d.state == State.HANDED_BACK


def test_pilot_takes_the_mode_released_at_once_and_back(sup):
    sup.step(OK)
    d = sup.step(obs(in_control=False, mode="FBWA"))
    assert d.state == State.RELEASED and d.release and not d.command
    assert "FBWA" in d.text
    assert sup.step(obs(in_control=False, mode="FBWA")).state == State.RELEASED
    assert sup.step(OK).state == State.ENGAGED  # the pilot gave GUIDED back


def test_mavlink_silence_stops_commanding(sup):
    sup.step(OK)
    d = sup.step(obs(link_ok=False, have_state=False))
    assert d.state == State.LINK_LOST and d.release and not d.command
    assert sup.step(OK).state == State.ENGAGED
    assert sup.transitions["engaged->link_lost"] == 1


def test_no_track_no_state_no_orbit_wait(sup):
    assert sup.step(obs(track_age_s=float("inf"))).state == State.WAITING
    assert sup.step(obs(have_state=False)).state == State.WAITING
    assert sup.step(obs(have_orbit=False)).state == State.WAITING


def test_amend_adds_a_solver_fallback(sup):
    d = sup.step(OK)
    d2 = sup.amend(d, "solver_fallback")
    assert d2.state == State.DEGRADED and "solver_fallback" in d2.reasons and d2.changed
    assert sup.amend(sup.step(obs(in_control=False)), "solver_fallback").state == State.RELEASED


def test_bad_thresholds(params):
    c = dataclasses.replace(params.companion, track_predict_s=20.0, track_hold_s=10.0)
    with pytest.raises(ValueError, match="track_predict_s"):
        Supervisor(c)


def test_pair_pending_holds_engagement_only_before_commanding(sup):
    pending = obs(pair_ok=False, pair_pending=True)
    d = sup.step(pending)
    assert d.state == State.WAITING and not d.command and "first plan" in d.text
    d = sup.step(OK)
    assert d.state == State.ENGAGED
    d = sup.step(pending)  # already commanding: a late pair plan is only a degradation
    assert d.state == State.DEGRADED and d.command and "pair_missing" in d.reasons
