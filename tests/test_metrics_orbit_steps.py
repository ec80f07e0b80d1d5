"""The steady/after-a-step split of the orbit-steps benchmark."""

from __future__ import annotations

import numpy as np

from sim.bench.bench_orbit_steps import steady_mask


def test_steps_in_centre_height_and_nan_mark_the_next_settle_window():
    t = np.arange(0.0, 20.0, 0.5)
    c = np.zeros((len(t), 2))
    h = np.full(len(t), 50.0)
    c[t >= 3.0, 0] = 8.0  # centre step at t = 3
    h[t >= 12.0] = 56.0  # height step at t = 12
    h[t == 18.0] = np.nan  # no orbit for one sample
    s = steady_mask(t, c, h, step_m=5.0, settle_s=5.0)
    expect = ~(((t >= 3.0) & (t < 8.0)) | ((t >= 12.0) & (t < 17.0)) | (t >= 18.0))
    assert np.array_equal(s, expect)


def test_small_moves_are_steady():
    t = np.arange(0.0, 10.0, 0.5)
    c = np.column_stack([4.0 * t, np.zeros_like(t)])  # 2 m per sample: a moving orbit
    h = 50.0 + 4.9 * (t > 5)
    assert steady_mask(t, c, h).all()
