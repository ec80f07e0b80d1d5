"""The companion against the PX4 emulator over real UDP: the operator enables OFFBOARD (the
companion's primed stream makes it possible), attitude+thrust streamed, orbit reached,
released when the operator leaves OFFBOARD, and a lost track handed back to PX4 Hold."""

from __future__ import annotations

import pytest

from companion.supervisor import State
from tests._companion_peer import make_table
from tests._companion_sitl import sitl
from tests.test_companion_sitl_ardupilot import convoy_near

pytestmark = pytest.mark.slow

OFFBOARD = 6.0
AUTO, LOITER = 4.0, 3.0


@pytest.fixture(scope="module")
def table(tmp_path_factory):
    return make_table(tmp_path_factory.mktemp("sitlpx4") / "o.table", x0=-1000, y0=-400,
                      size_m=3000)


def test_offboard_engage_orbit_release_and_hand_back(params, table):
    c = params.companion
    with sitl(params, table, personality="px4", speedup=4.0) as s:
        assert s.link.autopilot == "px4"
        s.convoy = convoy_near(s)
        assert s.wait(lambda: s.comp.supervisor.state == State.WAITING, 5)
        s.gcs_set_mode(OFFBOARD)  # the documented way to give the companion control
        assert s.wait(lambda: s.link.state() is not None and s.link.state().mode == "OFFBOARD", 5)
        assert s.wait(lambda: s.comp.supervisor.state == State.ENGAGED, 5)
        # the loop thread sets ENGAGED before that tick's command is sent: wait for the send
        assert s.wait(lambda: any(x.kind == "attitude_thrust" for x in s.comp.last_sent), 2)
        s.wait(lambda: False, 40.0)
        errs = []
        for _ in range(10):
            s.wait(lambda: False, 1.0)
            errs.append(s.orbit_error())
        assert s.link.state().mode == "OFFBOARD"  # the 10 Hz stream kept PX4 in OFFBOARD
        assert sum(errs) / len(errs) < 12.0, errs
        # the operator takes it back: released at once
        s.gcs_set_mode(AUTO, LOITER)
        assert s.wait(lambda: s.comp.supervisor.state == State.RELEASED, 5)
        assert s.comp.stream() == []
        # and gives it again; then the track is lost: hold, then PX4 Hold
        s.gcs_set_mode(OFFBOARD)
        assert s.wait(lambda: s.comp.supervisor.state in (State.ENGAGED, State.DEGRADED), 8)
        s.feeding = False
        assert s.wait(lambda: s.comp.supervisor.state == State.HANDED_BACK, c.track_hold_s + 5)
        assert s.wait(lambda: s.link.state().mode == "AUTO.LOITER", 5)
        assert s.comp.supervisor.state == State.HANDED_BACK  # not a "release"
