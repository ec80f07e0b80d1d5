"""The adapters' course-rate loop (:class:`TurnRateLoop`): the error integrated over an
interval is the error against the command that stood over it, not against a new command
given at its end; the trim clamp; bad measurements, times and commands never poison it."""

from __future__ import annotations

import math

import pytest

from companion.adapters import ArduPlaneAdapter, Px4Adapter
from companion.adapters.base import TurnRateLoop, quaternion_to_euler
from companion.datatypes import GuidanceCommand
from tests._companion_peer import ORIGIN
from tests.test_adapter_ardupilot import RecordingPort, state

KI = 0.6  # TurnRateLoop's default gain, which both adapters use


def test_a_command_step_integrates_the_standing_commands_error() -> None:
    loop = TurnRateLoop()
    assert loop.ki == KI
    # 0.1 rad/s commanded and flown for 0.5 s: no error behind the step to 0.3 rad/s
    assert loop.effective(0.1, 0.1, 10.0) == pytest.approx(0.1)
    assert loop.effective(0.1, 0.1, 10.5) == pytest.approx(0.1)
    # the step: the interval 10.5..11.0 had 0.1 standing and 0.1 flown, so nothing is added
    # (charging the new command over it gave 0.3 + 0.6 * 0.2 * 0.5 = 0.36: ~20 % extra)
    assert loop.effective(0.3, 0.1, 11.0) == pytest.approx(0.3)
    # from then on the new command's error is integrated: 0.5 s of 0.3 - 0.1
    assert loop.effective(0.3, 0.1, 11.5) == pytest.approx(0.3 + KI * 0.2 * 0.5)


def test_a_step_after_a_real_error_keeps_only_that_error() -> None:
    loop = TurnRateLoop()
    loop.effective(0.2, 0.1, 10.0)  # 0.2 commanded, 0.1 flown for 0.5 s: 0.05 rad integrated
    assert loop.effective(0.2, 0.1, 10.5) == pytest.approx(0.2 + KI * 0.05)
    assert loop.effective(-0.3, 0.1, 11.0) == pytest.approx(-0.3 + KI * 0.1)  # 0.2 stood
    assert loop.effective(-0.3, 0.1, 11.5) == pytest.approx(-0.3 + KI * (0.1 - 0.2))


def test_the_trim_stays_clamped() -> None:
    loop = TurnRateLoop(ki=KI, max_trim_rad_s=0.15)
    for k in range(40):  # a plane that never turns: the trim winds up to its limit, no further
        out = loop.effective(0.3, 0.0, 10.0 + 0.5 * k)
    assert out == pytest.approx(0.3 + 0.15)
    for k in range(40):
        out = loop.effective(-0.3, 0.0, 30.0 + 0.5 * k)
    assert out == pytest.approx(-0.3 - 0.15)


def test_an_interval_ending_in_a_bad_measurement_is_skipped() -> None:
    for bad in (math.nan, math.inf, -math.inf):
        loop = TurnRateLoop()
        loop.effective(0.3, 0.0, 10.0)
        assert loop.effective(0.3, bad, 10.5) == pytest.approx(0.3 + KI * 0.0)
        # only 10.5..11.0 is integrated (0.3 stood, 0 flown), never 10.0..11.0
        assert loop.effective(0.3, 0.0, 11.0) == pytest.approx(0.3 + KI * 0.15)


def test_a_bad_time_or_command_restarts_the_interval() -> None:
    loop = TurnRateLoop()
    loop.effective(0.3, 0.0, 10.0)
    assert loop.effective(0.3, 0.0, 10.5) == pytest.approx(0.3 + KI * 0.15)
    assert loop.effective(0.3, 0.0, math.nan) == pytest.approx(0.3 + KI * 0.15)
    assert loop.effective(0.3, 0.0, 11.0) == pytest.approx(0.3 + KI * 0.15)  # nothing timed
    assert math.isnan(loop.effective(math.nan, 0.0, 11.5))  # (the adapters refuse it first)
    assert loop.effective(0.3, 0.0, 12.0) == pytest.approx(0.3 + KI * 0.15)  # not poisoned
    assert loop.effective(0.3, 0.0, 12.5) == pytest.approx(0.3 + KI * 0.25)  # 0.15/0.6 cap


def test_gaps_and_repeated_times_integrate_nothing() -> None:
    loop = TurnRateLoop()
    loop.effective(0.3, 0.0, 10.0)
    assert loop.effective(0.2, 0.0, 10.0) == pytest.approx(0.2)  # the same time: replaced
    assert loop.effective(0.2, 0.0, 13.0) == pytest.approx(0.2)  # a 3 s gap: not integrated
    assert loop.effective(0.2, 0.0, 12.0) == pytest.approx(0.2)  # time going back: neither
    loop.reset()
    assert loop.effective(0.3, 0.0, 12.5) == pytest.approx(0.3)


def _roll_for(w: float, v: float = 20.0) -> float:
    return -math.atan(v * w / 9.80665)


@pytest.mark.parametrize("which", ["ardupilot", "px4"])
def test_both_adapters_open_a_turn_step_with_the_command_alone(params, which: str) -> None:
    """Engaged, flying straight as commanded, then a 0.3 rad/s step: the roll sent is the
    feed-forward of 0.3 rad/s, and the standing command's error is integrated after."""
    port = RecordingPort()
    mode = "GUIDED" if which == "ardupilot" else "OFFBOARD"
    ad = (ArduPlaneAdapter(port, params, ORIGIN) if which == "ardupilot"
          else Px4Adapter(port, params, ORIGIN, stream_hz=10.0))
    level = state(mode=mode, turn_rate_rad_s=0.0, bank_rad=0.0)
    ad.engage(level, 10.0)
    ad.command(GuidanceCommand(20.0, 0.0, 0.0, 0.0), level, 10.0)
    ad.command(GuidanceCommand(20.0, 0.0, 0.0, 0.0), level, 10.5)
    w = 0.3
    ad.command(GuidanceCommand(20.0, w, 0.0, 0.0), level, 11.0)  # the step
    rolls = [quaternion_to_euler(c[2])[0] for c in port.of("attitude")]
    assert rolls[-1] == pytest.approx(_roll_for(w), abs=1e-6)  # no 0.09 rad/s of extra turn
    # banked as commanded now, turning at 0.2: 0.5 s of 0.1 rad/s error is trimmed in
    turning = state(mode=mode, turn_rate_rad_s=0.2, bank_rad=_roll_for(w))
    ad.command(GuidanceCommand(20.0, w, 0.0, 0.0), turning, 11.5)
    roll = quaternion_to_euler(port.of("attitude")[-1][2])[0]
    assert roll == pytest.approx(_roll_for(w + KI * 0.1 * 0.5), abs=1e-6)
