"""Medians of repeated SITL runs (``relay-sim mission all --repeat K``).

A SITL mission is a set of real OS processes at K x real time, so OS scheduling changes its
figures from one run to the next; one run's Table II misleads. :func:`aggregate` turns the
metrics of K runs of one case and guidance law (``metrics`` of each run's metrics.json,
None for a run that failed) into the median, min and max of every Table II figure over
the runs that finished, and for out of communication also in how many runs both UAVs were
out at the same sample at least once. Pure: no I/O, no numpy.
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

# the Table II figures that are one number per run (out of communication is three)
SCALARS = ("orbit_distance_m", "height_m", "angular_separation_deg", "u_v_effort_m",
           "u_chi_effort_rad", "u_gamma_effort_rad")
MAX_REPEAT = 20


@dataclass(frozen=True, slots=True)
class Spread:
    """One figure over the runs that have it (finite values only)."""

    median: float
    low: float
    high: float
    n: int  # runs that gave a finite value


@dataclass(frozen=True, slots=True)
class OutSpread:
    """Out-of-communication sample counts (UAV1, UAV2, both) over the runs: each of the
    three is its own median (the three medians need not come from one run)."""

    median: tuple[float, float, float]
    low: tuple[int, int, int]
    high: tuple[int, int, int]
    both_out_runs: int  # runs in which both UAVs were out at one sample at least once
    n: int  # runs with a count


@dataclass(frozen=True, slots=True)
class Aggregate:
    """K runs of one case and guidance law."""

    requested: int  # K
    finished: int  # runs that gave metrics (the rest failed)
    figures: dict[str, Spread | None]  # SCALARS -> spread (None: no run had the figure)
    out_of_comm: OutSpread | None

    def as_json(self) -> dict[str, Any]:
        return asdict(self)


def _number(v: Any) -> float | None:
    if isinstance(v, bool) or not isinstance(v, int | float):
        return None
    return float(v) if math.isfinite(v) else None


def spread(values: Sequence[Any]) -> Spread | None:
    """Median, min, max of the finite numbers in ``values`` (None, NaN, text skipped)."""
    got = [x for x in (_number(v) for v in values) if x is not None]
    if not got:
        return None
    return Spread(float(statistics.median(got)), min(got), max(got), len(got))


def _counts(v: Any) -> tuple[int, int, int] | None:
    if not isinstance(v, list | tuple) or len(v) != 3:
        return None
    nums = [_number(x) for x in v]
    if any(x is None or x < 0 or x != int(x) for x in nums):
        return None
    return (int(nums[0] or 0), int(nums[1] or 0), int(nums[2] or 0))


def out_spread(values: Sequence[Any]) -> OutSpread | None:
    """The out-of-communication counts [uav1, uav2, both] of each run (malformed skipped)."""
    got = [c for c in (_counts(v) for v in values) if c is not None]
    if not got:
        return None
    cols = list(zip(*got, strict=True))
    med = tuple(float(statistics.median(c)) for c in cols)
    lo = tuple(min(c) for c in cols)
    hi = tuple(max(c) for c in cols)
    return OutSpread((med[0], med[1], med[2]), (lo[0], lo[1], lo[2]), (hi[0], hi[1], hi[2]),
                     sum(1 for c in got if c[2] > 0), len(got))


def aggregate(runs: Sequence[Mapping[str, Any] | None]) -> Aggregate:
    """The spread of every Table II figure over ``runs`` (one metrics dict per requested
    run, None for a failed one; a run missing a figure, e.g. a minimal report, is left out
    of that figure only)."""
    done = [r for r in runs if r is not None]
    figures = {key: spread([r.get(key) for r in done]) for key in SCALARS}
    return Aggregate(len(runs), len(done), figures,
                     out_spread([r.get("out_of_comm") for r in done]))


def flight_order(cases: Sequence[str], guidances: Sequence[str],
                 repeat: int) -> list[tuple[int, str, str]]:
    """(run number from 1, case, guidance) in flying order: every case and law once, then
    again, so that slow drift of the machine's load does not bias one case."""
    if not 1 <= repeat <= MAX_REPEAT:
        raise ValueError(f"repeat {repeat} not in 1..{MAX_REPEAT}")
    return [(r, c, g) for r in range(1, repeat + 1) for c in cases for g in guidances]
