"""The paper-style area against the exact LOS test on the real map (a smaller sample than
the benchmark's 200 positions x 100 points), and its monotonicity in building heights."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from gcs_bridge.feasible import FeasibleArea, exact_visible
from gcs_bridge.feasible_check import agreement_study, ball_points
from gcs_bridge.urban import load_default_map
from gcs_bridge.urban.synthetic import box_map


def test_agreement_on_the_real_map(params):
    umap = load_default_map()
    rep = agreement_study(umap, params, n_positions=40, points_per_position=100, seed=5)
    assert rep.points == 4000
    assert rep.agreement >= 0.995, rep
    assert rep.far_from_area_boundary == 0, rep.examples


def test_sector_mode_is_conservative_above_the_antenna(params):
    umap = load_default_map()
    rep = agreement_study(umap, params, n_positions=15, points_per_position=200, seed=9, mode="sector")
    assert rep.area_only == 0, rep
    assert rep.agreement >= 0.995, rep


boxes = st.lists(
    st.tuples(st.floats(-150, 150), st.floats(-150, 150), st.floats(2, 40), st.floats(2, 40),
              st.floats(0.5, 60)),
    min_size=1, max_size=8,
)


@settings(max_examples=25, deadline=None)
@given(boxes=boxes, which=st.integers(0, 7), extra=st.floats(0.5, 80), seed=st.integers(0, 2**16))
def test_raising_a_building_never_enlarges_the_area(params, boxes, which, extra, seed):
    spec = [(x, y, x + w, y + d, h) for x, y, w, d, h in boxes]
    which %= len(spec)
    m1 = box_map(spec, bounds=(-400, -400, 400, 400))
    hs = m1.heights_m.copy()
    hs[which] += extra
    m2 = m1.with_heights(hs)
    rng = np.random.default_rng(seed)
    c = np.array([rng.uniform(-200, 200), rng.uniform(-200, 200)])
    za = params.feasible.convoy_antenna_height_m
    pts = ball_points(np.array([*c, za]), 300.0, 600, rng)
    e1 = exact_visible(m1, np.array([*c, za]), pts, 300.0)
    e2 = exact_visible(m2, np.array([*c, za]), pts, 300.0)
    assert not np.any(e2 & ~e1)
    for mode in ("ray", "sector"):
        a1 = FeasibleArea.build(m1, c, params, mode=mode).contains(pts)
        a2 = FeasibleArea.build(m2, c, params, mode=mode).contains(pts)
        assert not np.any(a2 & ~a1), mode
