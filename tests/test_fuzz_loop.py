"""Fuzzing the whole companion tick: hostile vehicle states (NaN, inf, absurd), convoy tracks
(decoded, so valid as payloads but anywhere in time and space), pair plans and modes,
tick after tick on a ManualClock. Nothing raises out of ``tick()`` and nothing outside the
envelope reaches the MAVLink port (CheckingPort asserts every value)."""

from __future__ import annotations

import io
import json
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from companion import messages as m
from companion.adapters import make_adapter
from companion.clock import ManualClock
from companion.datatypes import OrbitLookup, VehicleState
from companion.loop import Companion
from companion.lvfg import Lvfg
from companion.zenoh_link import Received, ZenohLink
from companion.zenoh_session import ZenohOptions
from tests._companion_peer import ORIGIN
from tests.test_envelope_clamp import CheckingPort

REACHED = {"commands": 0, "sent": 0}


class FuzzLink(CheckingPort):
    def __init__(self, params: Any, clock: ManualClock, autopilot: str) -> None:
        self.zbox = [0.0]
        super().__init__(params, self.zbox)
        self.clock = clock
        self.autopilot = autopilot
        self.vs: VehicleState | None = None
        self.counters: dict[str, int] = {}
        self.is_silent = False

    def silent(self) -> bool:
        return self.is_silent

    def state(self) -> VehicleState | None:
        return None if self.is_silent else self.vs

    def statustext(self, severity: int, text: str) -> bool:
        assert isinstance(text, str)
        return True

    def named_value_float(self, name: str, value: float) -> bool:
        return math.isfinite(value)


@dataclass
class FuzzBus:
    """Tracks/plans in; publishing goes through a real (unopened) ZenohLink's encoders."""

    pair_alive: bool = True
    tracks: list[Any] = field(default_factory=list)
    plan: Received | None = None
    real: ZenohLink = field(default_factory=lambda: ZenohLink(
        ZenohOptions(), mission="demo", uav_id="uav1", pair_id="uav2", now=lambda: 0.0))

    def take_tracks(self) -> list[Any]:
        out, self.tracks = self.tracks, []
        return out

    def pair_plan(self) -> Received | None:
        return self.plan

    def no_fly_set(self) -> Received | None:
        return None

    def publish_plan(self, msg: m.PlanMsg) -> bool:
        return self.real.publish_plan(msg)

    def publish_status(self, msg: m.StatusMsg) -> bool:
        return self.real.publish_status(msg)

    def counters_copy(self) -> dict[str, int]:
        return self.real.counters_copy()


class Orbits:
    def lookup(self, xy: Any) -> OrbitLookup:
        xy = np.asarray(xy, dtype=float)
        ok = np.isfinite(xy).all(axis=1) & (np.abs(xy) < 5e3).all(axis=1)
        c = np.where(ok[:, None], xy + np.array([0.0, 30.0]), np.nan)
        return OrbitLookup(c, np.where(ok, 80.0, np.nan), np.zeros(len(xy)), ok)


wild = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-300.0, 300.0),
                 st.sampled_from([math.nan, math.inf, -math.inf, 1e300, 0.0, 20.0]))
sane = st.tuples(st.floats(-100, 100), st.floats(-100, 100), st.floats(40, 120),
                 st.floats(-3.1, 3.1), st.floats(10, 30), st.floats(-0.5, 0.5),
                 st.floats(-0.2, 0.2))
tick_in = st.tuples(
    st.one_of(st.none(), st.tuples(wild, wild, wild, wild, wild, wild, wild),  # state
              sane, sane, sane),
    st.sampled_from(["GUIDED", "GUIDED", "OFFBOARD", "OFFBOARD", "MANUAL", "RTL", ""]),
    st.one_of(st.none(), st.tuples(st.floats(-50, 50), st.floats(-1e4, 1e4),
                                   st.floats(-1e4, 1e4), st.floats(-50, 50)),
              st.tuples(st.floats(-2, 0), st.floats(-50, 50), st.floats(-50, 50),
                        st.floats(-10, 10))),  # track
    st.booleans(),  # silent link
    st.one_of(st.none(), st.floats(-1e4, 1e4)),  # pair plan offset
)


@settings(deadline=None, suppress_health_check=list(HealthCheck), max_examples=150)
@given(ticks=st.lists(tick_in, min_size=3, max_size=15),
       autopilot=st.sampled_from(["ardupilot", "px4"]))
def test_no_exception_out_of_the_tick_and_nothing_outside_the_envelope(params, ticks,
                                                                        autopilot):
    clock = ManualClock(100.0)
    link = FuzzLink(params, clock, autopilot)
    bus = FuzzBus()
    log = io.StringIO()
    comp = Companion(params, uav_id="uav1", orbits=Orbits(), guidance=Lvfg(params),
                     fallback=Lvfg(params), link=link,
                     make_adapter=lambda kind: make_adapter(kind, link, params, ORIGIN),
                     clock=clock, bus=bus, log_file=log)
    seq = 0
    for st_vals, mode, trk, silent, pair in ticks:
        now = clock.now()
        if st_vals is not None:
            x, y, z, chi, v, w, g = st_vals
            link.vs = VehicleState(now, x, y, z, chi, g, v, w, mode=mode, armed=True)
            link.zbox[0] = z
        else:
            link.vs = None
        link.is_silent = silent
        if trk is not None:
            seq += 1
            dt, x0, y0, vx = trk
            t_last = now + dt
            raw = json.dumps({"schema": m.TRACK_SCHEMA, "version": 1, "seq": seq,
                              "stamp_s": t_last, "recent": [[t_last - 1.0, x0 - vx, y0],
                                                            [t_last, x0, y0]]})
            bus.tracks.append(Received(m.decode_track(raw), now))
        if pair is not None:
            pts = tuple(m.PlanPoint(now + 0.5 * k, pair + 20.0 * k, 30.0, 80.0)
                        for k in range(7))
            bus.plan = Received(m.PlanMsg("uav2", seq, now, pts), now)
        comp.tick()  # must never raise
        for _ in range(4):
            clock.advance(0.1)
            comp.stream()
        clock.advance(0.1)
    REACHED["commands"] += comp.counters.commands
    REACHED["sent"] += link.sent
    lines = [json.loads(s) for s in log.getvalue().splitlines()]
    assert len(lines) == len(ticks)  # every tick logged, as JSON without NaN
    assert [r["tick"] for r in lines] == list(range(1, len(ticks) + 1))


def test_the_fuzzer_reached_commanding(params):
    """The property test above is only worth something if some examples engaged and sent
    commands through the clamp (it runs first in this module; run alone, run it here)."""
    if REACHED["commands"] == 0:
        test_no_exception_out_of_the_tick_and_nothing_outside_the_envelope(params)
    assert REACHED["commands"] >= 5 and REACHED["sent"] > 0
