"""The companion's named failure states and their transitions (pure logic, no I/O).

States (``State``) and what the companion does in each:

- ``starting``: no autopilot heard yet. Sends nothing but its heartbeat.
- ``waiting``: autopilot up but not in the control mode (GUIDED / OFFBOARD), or no convoy
  track, vehicle state or valid orbit yet, or (for at most ``pair_timeout_s`` after start)
  the pair UAV is alive but its first plan has not arrived. Sends no guidance (PX4: primes the setpoint
  stream that OFFBOARD needs, which PX4 ignores outside OFFBOARD).
- ``engaged``: commanding; ``degraded``: commanding with a named degradation:
  ``track_stale`` (predicting from the last track, up to ``track_predict_s``),
  ``pair_missing`` (flying alone, separation term off), ``solver_fallback`` (previous plan
  shifted or LVFG this tick), ``outside_table`` (convoy outside the table or in a masked
  cell: the last valid orbit is held).
- ``holding``: the track is older than ``track_predict_s``: the last orbit is held (fixed
  orbit for every stage) until ``track_hold_s``.
- ``handed_back``: the track is older than ``track_hold_s``: the autopilot was told to loiter
  at the last orbit centre (ArduPlane DO_REPOSITION, PX4 Hold) and the companion stopped
  commanding. A fresh track (age <= ``fresh_s``) in the control mode re-engages.
- ``released``: the pilot took the mode away: stop commanding at once, report it, never
  fight; re-engage only when the pilot gives the mode back.
- ``link_lost``: no message from the autopilot for ``mavlink_timeout_s``: stop commanding, keep
  reconnecting.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from companion.params import CompanionParams


class State(enum.Enum):
    STARTING = "starting"
    WAITING = "waiting"
    ENGAGED = "engaged"
    DEGRADED = "degraded"
    HOLDING = "holding"
    HANDED_BACK = "handed_back"
    RELEASED = "released"
    LINK_LOST = "link_lost"


COMMANDING = frozenset({State.ENGAGED, State.DEGRADED, State.HOLDING})

# what the operator monitor (companion.messages.STATES) shows for each state
STATUS_STATE = {
    State.STARTING: "starting",
    State.WAITING: "waiting",
    State.ENGAGED: "engaged",
    State.DEGRADED: "degraded",
    State.HOLDING: "holding",
    State.HANDED_BACK: "released",
    State.RELEASED: "released",
    State.LINK_LOST: "waiting",
}


@dataclass(frozen=True, slots=True)
class Observation:
    """What the supervisor looks at, once per tick."""

    autopilot_seen: bool
    link_ok: bool
    mode: str
    in_control: bool
    have_state: bool
    track_age_s: float  # inf without a track
    have_orbit: bool  # a valid orbit is held (now or earlier)
    orbit_now_valid: bool  # the convoy's current cell has a valid orbit
    pair_ok: bool
    # the pair UAV is alive (liveliness) but its first plan has not arrived yet, and this
    # companion started less than pair_timeout_s ago: do not engage blind to it
    pair_pending: bool = False


@dataclass(frozen=True, slots=True)
class Decision:
    state: State
    reasons: tuple[str, ...]
    command: bool  # run guidance and send its command this tick
    hold_last_orbit: bool  # every stage gets the last orbit (holding)
    hand_back: bool  # send the hand-back (loiter) now, once
    release: bool  # stop the adapter now (pilot took the mode, link lost, ...)
    changed: bool  # state or reasons differ from the last tick (-> STATUSTEXT)

    @property
    def text(self) -> str:
        why = ", ".join(self.reasons)
        return f"{self.state.value}: {why}" if why else self.state.value


class Supervisor:
    def __init__(self, p: CompanionParams, *, fresh_s: float | None = None) -> None:
        self.p = p
        self.fresh_s = fresh_s if fresh_s is not None else 3.0 * p.tick_s
        if not self.fresh_s <= p.track_predict_s <= p.track_hold_s:
            raise ValueError("need fresh_s <= track_predict_s <= track_hold_s")
        self.state = State.STARTING
        self.reasons: tuple[str, ...] = ()
        self.transitions: dict[str, int] = {}

    def step(self, o: Observation) -> Decision:
        prev, prev_reasons = self.state, self.reasons
        state, reasons = self._decide(prev, o)
        changed = state != prev or reasons != prev_reasons
        if state != prev:
            key = f"{prev.value}->{state.value}"
            self.transitions[key] = self.transitions.get(key, 0) + 1
        self.state, self.reasons = state, reasons
        return Decision(
            state=state,
            reasons=reasons,
            command=state in COMMANDING,
            hold_last_orbit=state == State.HOLDING,
            hand_back=state == State.HANDED_BACK and prev != State.HANDED_BACK,
            release=prev in COMMANDING and state not in COMMANDING,
            changed=changed,
        )

    def amend(self, d: Decision, reason: str) -> Decision:
        """Add a reason found during the tick (the guidance fell back): engaged -> degraded."""
        if not d.command or reason in d.reasons:
            return d
        state = State.DEGRADED if d.state == State.ENGAGED else d.state
        reasons = (*d.reasons, reason)
        self.state, self.reasons = state, reasons
        return Decision(state, reasons, d.command, d.hold_last_orbit, d.hand_back, d.release,
                        True)

    def _decide(self, prev: State, o: Observation) -> tuple[State, tuple[str, ...]]:
        p = self.p
        if not o.autopilot_seen:
            return State.STARTING, ("no autopilot heartbeat yet",)
        if not o.link_ok:
            return State.LINK_LOST, (f"no message from the autopilot for {p.mavlink_timeout_s:g} s",)
        if not o.in_control:
            if prev == State.HANDED_BACK:
                return State.HANDED_BACK, (f"autopilot in {o.mode or '?'} after hand-back",)
            if prev in COMMANDING or prev == State.RELEASED:
                return State.RELEASED, (f"pilot switched to {o.mode or '?'}",)
            return State.WAITING, (f"autopilot in {o.mode or '?'}, not in the control mode",)
        age = o.track_age_s
        if prev == State.HANDED_BACK and not age <= self.fresh_s:
            return State.HANDED_BACK, ("waiting for a fresh convoy track",)
        if not o.have_state:
            return State.WAITING, ("vehicle telemetry incomplete or stale",)
        if math.isinf(age):
            return State.WAITING, ("no convoy track yet",)
        if not o.have_orbit:
            return State.WAITING, ("no valid orbit for the convoy yet",)
        if age > p.track_hold_s:
            return State.HANDED_BACK, (f"convoy track {age:.0f} s old: handed back",)
        if age > p.track_predict_s:
            return State.HOLDING, (f"convoy track {age:.0f} s old: holding the last orbit",)
        reasons: list[str] = []
        if age > self.fresh_s:
            reasons.append("track_stale")
        if not o.pair_ok:
            reasons.append("pair_missing")
        if not o.orbit_now_valid:
            reasons.append("outside_table")
        if o.pair_pending and prev not in COMMANDING:
            # a restarted companion that engaged before hearing its pair's plan planned
            # through the pair's airspace and swung hard away one tick later
            return State.WAITING, ("pair UAV alive: waiting for its first plan",)
        return (State.DEGRADED if reasons else State.ENGAGED), tuple(reasons)
