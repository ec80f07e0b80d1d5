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

    def not_flown(self) -> None:
        self.inner.not_flown()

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


class GpsNoise:
    """A relay ``transform_down``: Gaussian noise (``sigma_m`` horizontal, ``sigma_z_m``
    vertical, ``sigma_v_m_s`` on the velocity) on every GLOBAL_POSITION_INT the autopilot
    sends, re-packed as the same system (unsigned links only). Seeded."""

    def __init__(self, sigma_m: float = 2.0, sigma_z_m: float = 3.0, sigma_v_m_s: float = 0.3,
                 seed: int = 0) -> None:
        from pymavlink.dialects.v20 import ardupilotmega as mav2

        self._mav2 = mav2
        self._parser = mav2.MAVLink(None)
        self._parser.robust_parsing = True
        self._rng = random.Random(seed)
        self.sigma_m, self.sigma_z_m, self.sigma_v = sigma_m, sigma_z_m, sigma_v_m_s
        self.noised = 0

    def __call__(self, data: bytes) -> bytes:
        import math

        try:
            msgs = self._parser.parse_buffer(data) or []
        except Exception:
            return data
        if not any(m.get_type() == "GLOBAL_POSITION_INT" for m in msgs):
            return data
        out = b""
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                continue
            if m.get_type() == "GLOBAL_POSITION_INT":
                g = self._rng.gauss
                dlat = g(0.0, self.sigma_m) / 6_371_000.0
                dlon = g(0.0, self.sigma_m) / (6_371_000.0 * max(0.1, math.cos(m.lat * 1e-7 * math.pi / 180)))
                m.lat = int(m.lat + math.degrees(dlat) * 1e7)
                m.lon = int(m.lon + math.degrees(dlon) * 1e7)
                m.alt = int(m.alt + g(0.0, self.sigma_z_m) * 1000)
                m.vx = max(-32768, min(32767, int(m.vx + g(0.0, self.sigma_v) * 100)))
                m.vy = max(-32768, min(32767, int(m.vy + g(0.0, self.sigma_v) * 100)))
                self.noised += 1
            packer = self._mav2.MAVLink(None, srcSystem=m.get_srcSystem(),
                                        srcComponent=m.get_srcComponent())
            packer.seq = m.get_seq()
            out += m.pack(packer)
        return out
