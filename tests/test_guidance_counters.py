"""The guidance counters stay bounded over a long flight (the soak criterion)."""

from __future__ import annotations

from companion.guidance import GuidanceCounters


def test_solve_time_history_is_bounded():
    c = GuidanceCounters()
    for i in range(10_000):
        c.solve_time_s.append(float(i))
    assert len(c.solve_time_s) == c.solve_time_s.maxlen
    assert c.solve_time_s[-1] == 9999.0  # the newest are kept
