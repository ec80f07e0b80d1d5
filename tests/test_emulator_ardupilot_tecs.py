"""ArduPlane personality: TECS_HDEM_TCONST (real ArduPlane's height-demand filter, opt-in),
and the climb a companion gets from GUIDED_CHANGE_ALTITUDE targets re-sent a little ahead
(the ArduPlane adapter's altitude interface), over real UDP in simulator time."""

from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from sim.autopilot.core import VehicleConfig
from sim.world import World
from tests.emulator_link import Link

ASK_M_S = 4.0


def _gain(tconst: float, lead_s: float) -> float:
    """Climb flown / asked when, every 0.5 s, the target is set lead_s x 4 m/s above the
    aircraft (measured over the last 10 of 15 s)."""
    cfg = VehicleConfig(udp_port=0, tcp_port=0, boot_delay_s=0.0, start="air",
                        params={"TECS_HDEM_TCONST": tconst})
    with World([cfg], speedup=None) as w:
        link = Link(w)
        link.pump(1.0)
        h5 = 0.0
        for k in range(30):
            z = link.rel_alt_m()
            assert link.int_(mav.MAV_CMD_GUIDED_CHANGE_ALTITUDE, z=z + ASK_M_S * lead_s,
                             frame=mav.MAV_FRAME_GLOBAL_RELATIVE_ALT) == mav.MAV_RESULT_ACCEPTED
            link.pump(0.5)
            if k == 9:
                h5 = link.rel_alt_m()
        gain = (link.rel_alt_m() - h5) / 10.0 / ASK_M_S
        link.close()
    return gain


def test_one_tick_targets_climb_slowly_and_slower_with_the_real_filter() -> None:
    off = _gain(0.0, 0.5)
    real = _gain(3.0, 0.5)
    assert 0.15 < off < 0.45  # 0.6/s x 0.5 s, decaying within each tick
    assert real < 0.75 * off  # TECS_HDEM_TCONST = 3 s: about lead / 3 s
    assert _gain(-1.0, 0.5) == pytest.approx(off, abs=0.05)  # <= 0 is off


def test_a_lead_of_the_filter_time_constant_gives_the_asked_climb() -> None:
    assert 0.75 < _gain(3.0, 3.0) < 1.15
    assert 0.7 < _gain(0.0, 1.0 / 0.6) < 1.15  # the emulator's own height loop


def test_a_big_step_is_still_reached_with_the_filter() -> None:
    cfg = VehicleConfig(udp_port=0, tcp_port=0, boot_delay_s=0.0, start="air",
                        params={"TECS_HDEM_TCONST": 3.0})
    with World([cfg], speedup=None) as w:
        link = Link(w)
        link.pump(1.0)
        h0 = link.rel_alt_m()
        assert link.int_(mav.MAV_CMD_GUIDED_CHANGE_ALTITUDE, z=h0 + 30.0,
                         frame=mav.MAV_FRAME_GLOBAL_RELATIVE_ALT) == mav.MAV_RESULT_ACCEPTED
        peak = h0
        for _ in range(50):
            link.pump(0.5)
            peak = max(peak, link.rel_alt_m())
        assert abs(link.rel_alt_m() - (h0 + 30.0)) < 2.5
        assert peak < h0 + 33.0  # no big overshoot
        link.close()
