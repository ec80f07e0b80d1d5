"""Injectable faults for the companion's guidance (tests, SITL runs, benchmarks).

:class:`FaultyGuidance` wraps a real guidance law (the NMPC) behind the same ``Guidance``
protocol and, on the ticks a :class:`FaultPlan` names, either makes the solve fail (raise,
as a broken solver would) or overrun (the injected clock is advanced past the tick while
"solving", and the wrapped NMPC is told it was late through its injectable timer), so the
loop's fallback within the same tick can be tested and measured. Everything is
deterministic: faults are picked by call index or by a seeded probability.
"""

from __future__ import annotations

import random
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from companion.guidance import GuidanceCounters, GuidanceInput, GuidanceOutput


class InjectedSolverFailure(RuntimeError):
    """Raised by :class:`FaultyGuidance` on a tick planned to fail."""


@dataclass(frozen=True, slots=True)
class FaultPlan:
    """Which solves fail / overrun: explicit call indices (0-based) and/or probabilities."""

    fail_calls: frozenset[int] = frozenset()
    overrun_calls: frozenset[int] = frozenset()
    fail_p: float = 0.0
    overrun_p: float = 0.0
    overrun_s: float = 0.7  # how long an overrunning solve "takes" (> the 0.5 s tick)
    seed: int = 0

    def __post_init__(self) -> None:
        for p in (self.fail_p, self.overrun_p):
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"fault probability {p} not in [0, 1]")
        if self.overrun_s <= 0:
            raise ValueError("overrun_s must be > 0")


@dataclass
class FaultCounts:
    calls: int = 0
    failed: int = 0
    overran: int = 0
    log: list[tuple[int, str]] = field(default_factory=list)


class LateTimer:
    """A perf-counter stand-in for the NMPC's ``timer``: once armed, every reading after
    the first (the solve's start) is ``extra_s`` later, so the NMPC sees its own solve as
    late and falls back inside the same call."""

    def __init__(self, base: Callable[[], float]) -> None:
        self.base = base
        self._extra_s = 0.0
        self._reads = 0

    def arm(self, extra_s: float) -> None:
        self._extra_s, self._reads = extra_s, 0

    def disarm(self) -> None:
        self._extra_s = 0.0

    def __call__(self) -> float:
        self._reads += 1
        return self.base() + (self._extra_s if self._reads > 1 else 0.0)


class FaultyGuidance:
    """A ``Guidance`` that injects failures and overruns into a wrapped law."""

    def __init__(self, inner: Any, plan: FaultPlan, *,
                 advance_clock: Callable[[float], None] | None = None,
                 late_timer: LateTimer | None = None) -> None:
        self.inner = inner
        self.plan = plan
        self.advance_clock = advance_clock
        self.late_timer = late_timer
        self.faults = FaultCounts()
        self._rng = random.Random(plan.seed)
        self.name = f"faulty-{inner.name}"

    @property
    def horizon(self) -> int:
        return int(self.inner.horizon)

    @property
    def ts_s(self) -> float:
        return float(self.inner.ts_s)

    @property
    def counters(self) -> GuidanceCounters:
        c: GuidanceCounters = self.inner.counters
        return c

    def reset(self) -> None:
        self.inner.reset()

    def step(self, inp: GuidanceInput) -> GuidanceOutput:
        k = self.faults.calls
        self.faults.calls += 1
        p = self.plan
        fail = k in p.fail_calls or (p.fail_p > 0 and self._rng.random() < p.fail_p)
        overrun = k in p.overrun_calls or (p.overrun_p > 0 and self._rng.random() < p.overrun_p)
        if fail:
            self.faults.failed += 1
            self.faults.log.append((k, "fail"))
            raise InjectedSolverFailure(f"injected solver failure (call {k})")
        if not overrun:
            return self.inner.step(inp)  # type: ignore[no-any-return]
        self.faults.overran += 1
        self.faults.log.append((k, "overrun"))
        if self.advance_clock is not None:
            self.advance_clock(p.overrun_s)  # the tick's wall time runs out while solving
        if self.late_timer is not None:
            self.late_timer.arm(p.overrun_s)
        try:
            return self.inner.step(inp)  # type: ignore[no-any-return]
        finally:
            if self.late_timer is not None:
                self.late_timer.disarm()
