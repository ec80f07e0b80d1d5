"""Fuzzing the Zenoh payload decoders (companion/messages.py) and what the loop does with a
decoded convoy track (companion/convoy_predict.py): any input either decodes to values
that satisfy the contract or raises PayloadError / TrackRejected, nothing else, and a
prediction from an accepted track is finite."""

from __future__ import annotations

import contextlib
import itertools
import json
import math
import random
from typing import Any

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from companion import messages as m
from companion.convoy_predict import ConvoyTrack, TrackRejected

FAST = settings(deadline=None, suppress_health_check=list(HealthCheck), max_examples=800)
DECODERS = [m.decode_track, m.decode_plan, m.decode_status, m.decode_sim_clock, m.decode_no_fly]

json_scalar = st.one_of(
    st.none(), st.booleans(), st.integers(), st.integers(-2**70, 2**70),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=30),
    st.sampled_from([1e10, 1e11, -1e11, 2**63, -1, 0, 1, "NaN", "", "-"]),
)
json_value = st.recursive(json_scalar, lambda c: st.lists(c, max_size=6)
                          | st.dictionaries(st.text(max_size=8), c, max_size=5), max_leaves=8)


def _dump_loose(obj: Any) -> bytes:
    """JSON as a hostile sender could write it: NaN/Infinity tokens allowed."""
    return json.dumps(obj, allow_nan=True).encode()


def _valid(schema: str) -> dict[str, Any]:
    base: dict[str, Any] = {"version": m.SCHEMA_VERSION, "schema": schema, "seq": 3,
                            "stamp_s": 10.0}
    if schema == m.TRACK_SCHEMA:
        base.update(recent=[[8.0, 0.0, 0.0], [9.0, 5.0, 0.0]], planned=[[10.0, 10.0, 0.0]],
                    fix_ok=True, source="gcs")
    elif schema == m.PLAN_SCHEMA:
        base.update(uav_id="uav1", points=[[10.0, 1.0, 2.0, 80.0], [10.5, 2.0, 2.0, 80.0]])
    elif schema == m.STATUS_SCHEMA:
        base.update(uav_id="uav1", state="engaged", position_m=[1.0, 2.0, 3.0],
                    orbit=[0.0, 0.0, 80.0, 60.0], counters={"ticks": 3}, in_area=True)
    elif schema == m.NO_FLY_SCHEMA:
        base.update(zones=[{"name": "a", "x_m": 10.0, "y_m": 20.0, "radius_m": 15.0},
                           {"x_m": -50.0, "y_m": 0.0, "radius_m": 5.0}])
    else:
        base.update(t_s=12.0)
    return base


SCHEMAS = [m.TRACK_SCHEMA, m.PLAN_SCHEMA, m.STATUS_SCHEMA, m.SIM_CLOCK_SCHEMA, m.NO_FLY_SCHEMA]
DECODER_OF = dict(zip(SCHEMAS, DECODERS, strict=True))


def _check_decoded(out: Any) -> None:
    """What a decoder returns satisfies the contract (finite, ordered, bounded)."""
    if isinstance(out, float):
        assert math.isfinite(out)
        return
    assert math.isfinite(out.stamp_s) and 0 <= out.seq < 2**63
    if isinstance(out, m.ConvoyTrackMsg):
        pts = out.recent + out.planned
        assert out.recent and all(math.isfinite(v) and abs(v) <= 1e10
                                  for p in pts for v in (p.t_s, p.x_m, p.y_m))
        ts = [p.t_s for p in out.recent]
        assert all(b > a for a, b in itertools.pairwise(ts))
    elif isinstance(out, m.NoFlyMsg):
        z = out.zones
        assert len(z.zones) <= 8 and len(set(z.names)) == len(z.names)
        assert all(math.isfinite(c.centre_x_m) and math.isfinite(c.centre_y_m)
                   and math.hypot(c.centre_x_m, c.centre_y_m) <= 20000.0
                   and 0.0 < c.radius_m <= 5000.0 for c in z.zones)
    elif isinstance(out, m.PlanMsg):
        assert out.points and all(math.isfinite(v) for p in out.points
                                  for v in (p.t_s, p.x_m, p.y_m, p.z_m))
        m.key_plan("demo", out.uav_id)  # the id is a valid key chunk
    else:
        assert out.state in m.STATES
        for vec in (out.position_m, out.orbit):
            assert vec is None or all(math.isfinite(v) for v in vec)


@FAST
@given(data=st.binary(max_size=400), which=st.sampled_from(DECODERS))
def test_random_bytes_only_ever_raise_payload_error(data, which):
    try:
        _check_decoded(which(data))
    except m.PayloadError as exc:
        assert exc.kind in ("json", "schema", "version", "field", "time", "size", "zone")


@settings(deadline=None, suppress_health_check=list(HealthCheck), max_examples=400)
@given(schema=st.sampled_from(SCHEMAS), key=st.sampled_from(
    ["recent", "planned", "points", "seq", "stamp_s", "uav_id", "state", "fix_ok", "source",
     "position_m", "orbit", "counters", "t_s", "version", "schema", "in_area", "solve_ms",
     "zones"]),
    value=json_value, drop=st.booleans())
def test_mutated_valid_payloads_decode_within_contract_or_are_refused(schema, key, value, drop):
    obj = _valid(schema)
    if drop:
        obj.pop(key, None)
    else:
        obj[key] = value
    with contextlib.suppress(m.PayloadError):
        _check_decoded(DECODER_OF[schema](_dump_loose(obj)))


@FAST
@given(schema=st.sampled_from(SCHEMAS[:2]), i=st.integers(0, 5), j=st.integers(0, 3),
       value=st.one_of(json_scalar, st.floats(-1e12, 1e12)))
def test_mutated_points_are_checked_one_by_one(schema, i, j, value):
    obj = _valid(schema)
    rows = obj["recent" if schema == m.TRACK_SCHEMA else "points"]
    row = rows[i % len(rows)]
    row[j % len(row)] = value
    with contextlib.suppress(m.PayloadError):
        _check_decoded(DECODER_OF[schema](_dump_loose(obj)))


def test_deep_nesting_and_oversize_are_refused_by_kind():
    deep = b"[" * 100_000 + b"]" * 100_000
    for dec in DECODERS:
        try:
            dec(deep)
        except m.PayloadError as exc:
            assert exc.kind in ("json", "size")
        else:  # pragma: no cover - a decoder accepted garbage
            raise AssertionError("deep nesting decoded")
    big = _valid(m.TRACK_SCHEMA)
    big["recent"] = [[float(k), 0.0, 0.0] for k in range(m.MAX_POINTS + 1)]
    try:
        m.decode_track(_dump_loose(big))
    except m.PayloadError as exc:
        assert exc.kind == "size"


finite = st.floats(-1e10, 1e10, allow_nan=False)
tval = st.one_of(st.floats(-1e6, 1e6, allow_nan=False), st.sampled_from([0.0, 5e-324, -5e-324,
                                                                          1e-6, 2e-6]))
times = st.lists(tval, min_size=1, max_size=6, unique=True)


@settings(deadline=None, suppress_health_check=list(HealthCheck), max_examples=400)
@given(t_recent=times, t_planned=st.lists(tval, max_size=4, unique=True),
       xy=st.lists(st.tuples(finite, finite), min_size=10, max_size=10),
       now=st.floats(-1e6, 1e6), ask=st.lists(st.floats(-1e7, 1e7), min_size=1, max_size=6))
def test_any_accepted_track_predicts_finite_bounded_positions(t_recent, t_planned, xy, now, ask):
    """A track the decoder accepts (built, encoded and decoded here) never makes the
    prediction non-finite or faster than the cap, whatever its times and positions."""
    rec = sorted(t_recent)
    pla = sorted(t for t in t_planned if t >= rec[-1])
    pts = [[t, *xy[k]] for k, t in enumerate(rec)]
    plan = [[t, *xy[9 - k]] for k, t in enumerate(pla)]
    payload = _dump_loose({**_valid(m.TRACK_SCHEMA), "recent": pts, "planned": plan})
    try:
        msg = m.decode_track(payload)
    except m.PayloadError as exc:  # points closer than MIN_POINT_DT_S
        assert exc.kind == "time"
        return
    tr = ConvoyTrack()
    try:
        tr.update(msg, now)
    except TrackRejected as exc:
        assert exc.kind in ("future", "old", "no_fix")
        return
    pred = tr.predict(np.array(ask), now)
    assert np.isfinite(pred.xy_m).all(), (pts, plan, ask)
    vx, vy = tr.velocity_m_s
    assert math.hypot(vx, vy) <= tr.max_speed_m_s + 1e-6
    assert pred.age_s >= 0.0


@settings(deadline=None, suppress_health_check=list(HealthCheck), max_examples=200)
@given(seq=st.integers(0, 2**63 - 1), stamp=st.floats(-1e9, 1e9),
       pts=st.lists(st.tuples(finite, finite, finite), min_size=1, max_size=30),
       uav=st.from_regex(r"[A-Za-z0-9_-]{1,20}", fullmatch=True))
def test_encode_decode_round_trips(seq, stamp, pts, uav):
    plan = m.PlanMsg(uav, seq, stamp, tuple(m.PlanPoint(float(k), x, y, z)
                                            for k, (x, y, z) in enumerate(pts)))
    assert m.decode_plan(m.encode_plan(plan)) == plan
    track = m.ConvoyTrackMsg(seq, stamp, tuple(m.TrackPoint(float(k), x, y)
                                               for k, (x, y, _) in enumerate(pts)))
    assert m.decode_track(m.encode_track(track)) == track


def _mutate(rng: random.Random, buf: bytes) -> bytes:
    b = bytearray(buf)
    for _ in range(rng.randint(1, 4)):
        op = rng.random()
        i = rng.randrange(len(b) + 1)
        if op < 0.3 and b:
            b[i % len(b)] ^= 1 << rng.randrange(8)
        elif op < 0.5:
            b[i:i] = rng.choice([b"NaN", b"Infinity", b"-", b"1e999", b"[", b"]", b",", b"\x00",
                                 b"\xff", b'"', b"0", b"9" * 30, b"{}", b"null"])
        elif op < 0.7 and b:
            del b[i:i + rng.randint(1, 8)]
        elif op < 0.85:
            b = b[:i]
        else:  # swap two digits' positions: times out of order, signs flipped
            j = rng.randrange(len(b) + 1)
            b[i:i], b[j:j] = b[j:j + 1], b[i:i + 1]
    return bytes(b)


def test_seeded_byte_mutation_fuzz_of_every_decoder():
    """20 000 mutated valid payloads (bit flips, injected tokens, cuts), seeded: each decodes
    within the contract or raises PayloadError; nothing else escapes."""
    rng = random.Random(7)
    seeds = [(DECODER_OF[s], json.dumps(_valid(s)).encode()) for s in SCHEMAS]
    kinds: dict[str, int] = {}
    accepted = 0
    for n in range(20_000):
        dec, raw = seeds[n % len(seeds)]
        try:
            _check_decoded(dec(_mutate(rng, raw)))
            accepted += 1
        except m.PayloadError as exc:
            kinds[exc.kind] = kinds.get(exc.kind, 0) + 1
    assert accepted > 100 and {"json", "field"} <= set(kinds)  # both paths exercised


def test_regression_subnormal_time_steps_found_by_the_fuzzer():
    """Found by fuzzing: times 1e-323 s apart passed 'strictly increasing' and made the
    interpolation slopes infinite (an inf convoy position). Now refused / ignored."""
    obj = {**_valid(m.TRACK_SCHEMA), "recent": [[-5e-324, 0.0, 0.0], [5e-324, 1e9, 0.0]],
           "planned": []}
    try:
        m.decode_track(_dump_loose(obj))
    except m.PayloadError as exc:
        assert exc.kind == "time"
    else:  # pragma: no cover
        raise AssertionError("subnormal step accepted")
    obj = {**_valid(m.TRACK_SCHEMA), "recent": [[-5e-324, -4e9, 4e9]],
           "planned": [[5e-324, -5e9, 2e9], [3e5, 5e9, -1e9]]}
    tr = ConvoyTrack()
    tr.update(m.decode_track(_dump_loose(obj)), 0.0)
    assert np.isfinite(tr.predict(np.array([0.0, -5e-324, 1.0]), 0.0).xy_m).all()


@FAST
@given(i=st.integers(0, 1), key=st.sampled_from(["name", "x_m", "y_m", "radius_m", "lat_deg", "r"]),
       value=json_value, drop=st.booleans())
def test_mutated_zones_are_checked_one_by_one(i, key, value, drop):
    obj = _valid(m.NO_FLY_SCHEMA)
    zone = obj["zones"][i]
    if drop:
        zone.pop(key, None)
    else:
        zone[key] = value
    try:
        _check_decoded(m.decode_no_fly(_dump_loose(obj)))
    except m.PayloadError as exc:
        assert exc.kind in ("zone", "json")

