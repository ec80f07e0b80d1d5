"""The emulated ArduPlane's DO_REPOSITION in GUIDED, as ArduPilot's source does it.

GCS_MAVLINK_Plane::handle_command_int_do_reposition (ArduPlane/GCS_MAVLink_Plane.cpp) calls
plane.set_mode(GUIDED), which returns at once when already in GUIDED (Plane::set_mode,
ArduPlane/system.cpp), so Mode::enter() does not reset guided_state: the roll override
(forced_rpy_cd / last_forced_rpy_ms), the CHANGE_SPEED target (target_airspeed_cm) and the
CHANGE_ALTITUDE target (target_location / target_alt_time_ms, re-applied every loop by
ModeGuided::update_target_altitude) all survive. It cancels a CHANGE_HEADING target
(target_heading_type = GUIDED_HEADING_NONE), then set_guided_WP moves the loiter point;
param3 > 0 sets the radius, param4 != 0 (not NaN) counter-clockwise. One behaviour per test,
lockstep world over real UDP.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from sim.autopilot.ardupilot import GUIDED, LOITER
from sim.autopilot.core import VehicleConfig
from sim.world import World
from tests.emulator_link import Link, angle_diff_deg

A = mav.MAV_RESULT_ACCEPTED
REPO = mav.MAV_CMD_DO_REPOSITION


@pytest.fixture
def air() -> Iterator[Link]:
    """A vehicle flying in GUIDED at 100 m, 20 m/s (booted)."""
    cfg = VehicleConfig(udp_port=0, tcp_port=0, boot_delay_s=0.0, start="air")
    with World([cfg], speedup=None) as w:
        link = Link(w)
        link.pump(1.0)
        yield link
        link.close()


def _repo(air: Link, n_m: float, e_m: float, *, p2: float = 0, p3: float = 0, p4: float = 0,
          rel_alt_m: float = 100.0) -> int | None:
    lat, lon = air.w.vehicles[0].vehicle.latlon_of(n_m, e_m)
    return air.int_(REPO, -1, p2, p3, p4, int(lat * 1e7), int(lon * 1e7), rel_alt_m)


def _dist_m(air: Link, n_m: float, e_m: float) -> float:
    v = air.w.vehicles[0].vehicle
    g = air.last("GLOBAL_POSITION_INT")
    n, e = v.ne_of_latlon(g.lat * 1e-7, g.lon * 1e-7)
    return math.hypot(n - n_m, e - e_m)


def test_roll_override_survives_a_reposition_then_lapses_to_the_new_point(air: Link) -> None:
    air.attitude(30.0)
    air.pump(0.5)
    assert _repo(air, 600.0, 0.0, p2=0, p3=60, p4=-1) == A  # in GUIDED: no mode change
    rolls = []
    for _ in range(8):  # 0.5 .. 2.1 s after the override: it still holds
        air.pump(0.2)
        rolls.append(air.roll_deg())
    assert min(rolls) > 25.0, rolls
    assert _dist_m(air, 600.0, 0.0) > 500.0
    air.pump(40.0)  # GUIDED_TIMEOUT lapsed: ArduPlane flies to the new point and loiters
    assert air.mode() == GUIDED
    d = []
    for _ in range(20):
        air.pump(0.5)
        d.append(_dist_m(air, 600.0, 0.0))
    assert 50.0 < sum(d) / len(d) < 90.0, d  # the commanded 60 m (+ the L1 law's few m)


def test_speed_and_altitude_targets_survive_a_reposition(air: Link) -> None:
    assert air.int_(mav.MAV_CMD_GUIDED_CHANGE_SPEED, 0, 26, 0) == A
    assert air.int_(mav.MAV_CMD_GUIDED_CHANGE_ALTITUDE, 0, 0, 0, 0, 0, 0, 125.0) == A
    air.pump(2.0)
    # the loiter point's own altitude (70 m) is not what is flown: CHANGE_ALTITUDE's is
    assert _repo(air, 0.0, 300.0, rel_alt_m=70.0) == A
    air.pump(12.0)
    assert air.airspeed() > 24.5  # still the CHANGE_SPEED target, not AIRSPEED_CRUISE 20
    assert air.rel_alt_m() > 115.0  # still climbing to 125 m, not sinking to 70 m


def test_reposition_cancels_a_change_heading_target(air: Link) -> None:
    target = (air.cog_deg() + 180.0) % 360.0
    assert air.long(mav.MAV_CMD_GUIDED_CHANGE_HEADING, 0, target, 5.0) == A
    air.pump(1.0)
    assert _repo(air, 0.0, 0.0, p3=80, p4=-1) == A  # loiter about the start point
    air.pump(40.0)
    course = []
    for _ in range(20):  # circling (the heading hold would fly straight on `target`)
        air.pump(0.5)
        course.append(air.cog_deg())
    assert max(abs(angle_diff_deg(c, target)) for c in course) > 90.0
    assert _dist_m(air, 0.0, 0.0) < 150.0


def test_radius_kept_and_direction_from_param4_without_param3(air: Link) -> None:
    assert _repo(air, 0.0, 0.0, p3=120, p4=-1) == A
    v = air.w.vehicles[0].vehicle
    assert v.loiter is not None and v.loiter.radius_m == 120.0 and v.loiter.ccw
    assert _repo(air, 10.0, 0.0, p3=0, p4=0) == A  # param3 0: ModeGuided's radius stays
    assert v.loiter.radius_m == 120.0 and not v.loiter.ccw  # param4 0: clockwise
    assert _repo(air, 20.0, 0.0, p3=math.nan, p4=math.nan) == A
    assert v.loiter.radius_m == 120.0 and not v.loiter.ccw  # NaN: clockwise
    assert (v.loiter.north_m, v.loiter.east_m) == pytest.approx((20.0, 0.0), abs=0.1)


def test_reposition_from_another_mode_enters_guided_and_resets_its_targets(air: Link) -> None:
    assert air.int_(mav.MAV_CMD_GUIDED_CHANGE_SPEED, 0, 27, 0) == A
    air.pump(6.0)
    assert air.airspeed() > 25.0
    air.set_mode(LOITER)
    assert _repo(air, 0.0, 0.0, p2=mav.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE, p3=80) == A
    air.pump(10.0)
    assert air.mode() == GUIDED
    assert abs(air.airspeed() - 20.0) < 1.5  # Mode::enter(): back to AIRSPEED_CRUISE


def test_set_mode_guided_while_in_guided_keeps_the_targets(air: Link) -> None:
    """Plane::set_mode returns at once when already in the mode: an operator (or a second
    GCS) asking for GUIDED again must not drop the companion's speed target and override."""
    assert air.mode() == GUIDED
    assert air.int_(mav.MAV_CMD_GUIDED_CHANGE_SPEED, 0, 27, 0) == A
    air.attitude(30.0)
    air.pump(0.5)
    assert air.set_mode(GUIDED) == A
    air.pump(1.0)
    assert air.roll_deg() > 25.0  # the override still holds
    air.pump(6.0)
    assert air.airspeed() > 25.0  # still the CHANGE_SPEED target, not AIRSPEED_CRUISE 20
