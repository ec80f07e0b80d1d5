"""The intermediate relay: where a third UAV should loiter so that the GCS reaches the two
convoy-following UAVs when it cannot reach them (or the convoy) directly.

The paper (Oh et al. 2018, Sec. II and V) adds such a UAV "around the medium point of the
line connecting the GCS and the convoy" but does not design it. Here it is a search:

- the following UAVs' desired orbits along the route (``gcs_bridge.orbit``, one per sample);
- candidate loiter centres on a grid within ``r_com_max`` of the GCS, at heights from the
  tallest building + ``eps2`` up to ``h_max``;
- stage 1 (coarse): per route sample, LOS (``gcs_bridge.feasible.exact_visible``) from the
  candidate centre to the orbit centre, times the share of (relay phase, follower phase)
  pairs within range of the GCS and of a follower (pure geometry);
- stage 2 (fine, the best few): the same over points of the relay's own loiter circle and of
  the followers' orbit circles (two followers half an orbit apart), so a point that only
  works from the middle of its circle loses.

The winner maximises the stage-2 coverage, then prefers lower, then nearer the paper's
midpoint. :func:`chain_connectivity` then flies everybody ideally (followers exactly on their
desired orbits at the nominal speed, pi apart; the relay on its loiter circle) and reports how
often the whole chain GCS - (relay) - UAV - convoy is connected, with and without the relay.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion import messages as m
from companion.guidance import NoFlyZone
from companion.no_fly import NAME_MAX
from companion.params import Params
from gcs_bridge.routes import Route

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
RELAY_SCHEMA = "convoy-relay/relay-point"
RELAY_VERSION = 1
ZONE_NAME_MAX = NAME_MAX + 4  # a zone's name, "gcs:"-prefixed when it is the GCS's

#: visible(umap, source_xyz (3,), points (N, 3), r_com_max_m) -> bool (N,)
VisibleFn = Callable[[Any, FloatArray, FloatArray, float], BoolArray]
#: orbits(umap, convoy_xy (K, 2), params) -> (cx, cy, h, r, ok) arrays of shape (K,)
OrbitFn = Callable[[Any, FloatArray, Params], tuple[FloatArray, FloatArray, FloatArray, FloatArray, BoolArray]]


class RelayPointError(ValueError):
    """No usable relay point, or a bad relay-point payload; the message says why."""


def key_relay_point(mission: str) -> str:
    return m.key_track(mission).replace("/convoy/track", "/relay/point")


@dataclass(frozen=True, slots=True)
class RelayPoint:
    x_m: float
    y_m: float
    height_m: float
    radius_m: float
    coverage: float  # stage-2 fraction of (sample, relay phase, follower phase) connected
    gcs_xyz: tuple[float, float, float]
    route: str = ""
    lat_deg: float | None = None
    lon_deg: float | None = None
    alt_amsl_m: float | None = None
    # with --gcs-no-fly: the GCS zone set the circle was last checked against (0: none), and
    # the zone it is known to cross while no circle clear of the zones is found ("": none)
    zones_seq: int = 0
    zone_conflict: str = ""

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["gcs_xyz"] = list(self.gcs_xyz)
        return d


def encode_relay_point(rp: RelayPoint) -> bytes:
    return json.dumps({"schema": RELAY_SCHEMA, "version": RELAY_VERSION, **rp.as_dict()},
                      allow_nan=False).encode("utf-8")


def decode_relay_point(payload: bytes | str) -> RelayPoint:
    try:
        obj = json.loads(payload)
    except (UnicodeDecodeError, json.JSONDecodeError, TypeError):
        raise RelayPointError("relay point payload is not JSON") from None
    if not isinstance(obj, dict) or obj.get("schema") != RELAY_SCHEMA or obj.get("version") != RELAY_VERSION:
        raise RelayPointError(f"not a {RELAY_SCHEMA} v{RELAY_VERSION} payload")

    def num(k: str, optional: bool = False) -> float | None:
        v = obj.get(k)
        if v is None and optional:
            return None
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise RelayPointError(f"relay point '{k}' must be a finite number")
        return float(v)

    g = obj.get("gcs_xyz")
    if not (isinstance(g, list) and len(g) == 3 and all(
            isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in g)):
        raise RelayPointError("relay point 'gcs_xyz' must be 3 finite numbers")
    cov = num("coverage") or 0.0
    radius = num("radius_m") or 0.0
    if not 0.0 <= cov <= 1.0 or radius <= 0:
        raise RelayPointError("relay point coverage must be in [0, 1] and radius positive")
    route = obj.get("route", "")
    seq = obj.get("zones_seq", 0)
    if isinstance(seq, bool) or not isinstance(seq, int) or not 0 <= seq < 2**53:
        raise RelayPointError("relay point 'zones_seq' must be a whole number >= 0")
    conflict = obj.get("zone_conflict", "")
    if not isinstance(conflict, str) or len(conflict) > ZONE_NAME_MAX:
        raise RelayPointError(f"relay point 'zone_conflict' must be a zone name of at most "
                              f"{ZONE_NAME_MAX} characters")
    return RelayPoint(float(num("x_m") or 0.0), float(num("y_m") or 0.0), float(num("height_m") or 0.0),
                      radius, cov, (float(g[0]), float(g[1]), float(g[2])),
                      route if isinstance(route, str) else "",
                      num("lat_deg", True), num("lon_deg", True), num("alt_amsl_m", True),
                      seq, conflict)


# --- the followers' orbits -----------------------------------------------------------------
@dataclass(frozen=True, slots=True, eq=False)
class FollowerOrbits:
    """Desired orbit of the following UAVs at each route sample."""

    t_s: FloatArray
    convoy_xy: FloatArray  # (K, 2)
    cx: FloatArray
    cy: FloatArray
    h: FloatArray
    r: FloatArray
    ok: BoolArray


def exact_orbits(umap: Any, xy: FloatArray, params: Params) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, BoolArray]:
    """The ground-truth desired orbits (``gcs_bridge.orbit.desired_orbits``) as arrays."""
    from gcs_bridge.orbit import desired_orbits

    res = desired_orbits(umap, xy, params, workers=1)
    ok = np.asarray(res.ok, dtype=bool)
    cx, cy, h, r = (np.nan_to_num(np.asarray(a, dtype=float)) for a in
                    (res.centre_xy_m[:, 0], res.centre_xy_m[:, 1], res.height_m, res.radius_m))
    return cx, cy, h, r, ok


def follower_orbits(umap: Any, route: Route, params: Params, step_s: float,
                    orbit_fn: OrbitFn | None = None) -> FollowerOrbits:
    s = route.sample(step_s)
    xy = np.ascontiguousarray(s[:, 1:])
    cx, cy, h, r, ok = (orbit_fn or exact_orbits)(umap, xy, params)
    return FollowerOrbits(s[:, 0], xy, cx, cy, h, r, ok)


def _visible() -> VisibleFn:
    """``exact_visible`` run on the calling thread only.

    The kernel is numba-parallel; for the many small batches of this search the thread-pool
    hand-off costs far more than it saves (about 20-30 ms per call against 0.5 ms on this
    2-core box under load), so each call runs single-threaded (numba's setting is per thread).
    """
    import numba

    from gcs_bridge.feasible import exact_visible

    def vis(umap: Any, src: FloatArray, pts: FloatArray, r: float) -> BoolArray:
        prev = numba.get_num_threads()
        numba.set_num_threads(1)
        try:
            return exact_visible(umap, src, pts, r)
        finally:
            numba.set_num_threads(prev)

    return vis


# --- search --------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class RelaySearch:
    grid_step_m: float = 25.0
    height_step_m: float = 15.0
    circle_points: int = 8
    coarse_every: int = 4  # stage 1 uses every n-th route sample
    top_k: int = 24
    radius_m: float | None = None  # loiter radius (default: params.orbit.r_d_m)
    heights_m: tuple[float, ...] = field(default=())  # explicit heights (default: a range)


def _circle(cx: FloatArray, cy: FloatArray, z: FloatArray, r: FloatArray, n: int) -> FloatArray:
    """(K, n, 3) points on circles."""
    a = np.linspace(0.0, 2 * math.pi, n, endpoint=False)
    return np.stack([cx[:, None] + r[:, None] * np.cos(a), cy[:, None] + r[:, None] * np.sin(a),
                     np.broadcast_to(z[:, None], (len(cx), n))], axis=-1)


def candidate_heights(umap: Any, params: Params, search: RelaySearch) -> FloatArray:
    if search.heights_m:
        hs = np.array(search.heights_m, dtype=float)
    else:
        lo = max(params.orbit.h_min_m, float(umap.max_height_m) + params.orbit.eps2_m)
        hs = np.arange(lo, params.orbit.h_max_m + 1e-9, search.height_step_m)
    floor = float(umap.max_height_m) + params.orbit.eps2_m
    hs = hs[(hs >= floor) & (hs <= params.orbit.h_max_m)]
    if hs.size == 0:
        raise RelayPointError(f"no loiter height between the roofs + eps2 ({floor:.0f} m) and h_max")
    return hs


def find_relay_point(umap: Any, gcs_xyz: tuple[float, float, float], orbits: FollowerOrbits,
                     params: Params, search: RelaySearch | None = None, *, route_name: str = "",
                     visible: VisibleFn | None = None,
                     no_fly: tuple[NoFlyZone, ...] = ()) -> RelayPoint:
    """The relay UAV's loiter circle (``no_fly``: only circles clear of every zone, each
    grown by ``[companion] no_fly_margin_m``, as the companions keep them: the relay UAV's own
    autopilot flies its loiter)."""
    srch = search or RelaySearch()
    vis = visible or _visible()
    r_com = params.feasible.r_com_max_m
    radius = srch.radius_m or params.orbit.r_d_m
    g = np.asarray(gcs_xyz, dtype=float)
    if not orbits.ok.any():
        raise RelayPointError("the following UAVs have no feasible orbit anywhere on the route")
    x0, y0, x1, y1 = (float(v) for v in umap.bounds)
    xs = np.arange(x0, x1 + 1e-9, srch.grid_step_m)
    ys = np.arange(y0, y1 + 1e-9, srch.grid_step_m)
    gx, gy = np.meshgrid(xs, ys)
    near = np.hypot(gx - g[0], gy - g[1]) <= r_com
    hs = candidate_heights(umap, params, srch)
    cxy = np.column_stack([gx[near], gy[near]])
    if len(cxy) == 0:
        raise RelayPointError("the GCS is farther than r_com_max from every point of the map")
    cand = np.concatenate([np.column_stack([cxy, np.full(len(cxy), h)]) for h in hs])
    cand = cand[vis(umap, g, cand, r_com)]
    if len(cand) == 0:
        raise RelayPointError("no candidate loiter point has LOS to the GCS within range")
    if no_fly:
        pad = params.companion.no_fly_margin_m
        clear = np.ones(len(cand), dtype=bool)
        for z in no_fly:
            clear &= (np.hypot(cand[:, 0] - z.centre_x_m, cand[:, 1] - z.centre_y_m)
                      >= radius + z.radius_m + pad)
        cand = cand[clear]
        if len(cand) == 0:
            raise RelayPointError(f"every loiter circle with LOS to the GCS crosses a no-fly zone "
                                  f"(grown by no_fly_margin_m {pad:g} m)")
    # stage 1, every n-th sample: LOS candidate centre - orbit centre (exact), times the share
    # of (relay phase, follower phase) pairs within range of the GCS and of a follower
    ks = np.flatnonzero(orbits.ok)[:: max(1, srch.coarse_every)]
    n = srch.circle_points
    ang = np.linspace(0.0, 2 * math.pi, n, endpoint=False)
    ring = np.column_stack([np.cos(ang), np.sin(ang)])  # (n, 2)
    rel = cand[:, None, :2] + radius * ring[None]  # (N, n, 2) relay circle
    g_in = np.hypot(rel[..., 0] - g[0], rel[..., 1] - g[1]) ** 2 + (cand[:, None, 2] - g[2]) ** 2 <= r_com**2
    score = np.zeros(len(cand))
    for k in ks:
        src = np.array([orbits.cx[k], orbits.cy[k], orbits.h[k]])
        los = vis(umap, src, cand, r_com)
        fol = np.array([orbits.cx[k], orbits.cy[k]]) + orbits.r[k] * ring  # (n, 2)
        d2 = ((rel[:, :, None, :] - fol[None, None]) ** 2).sum(-1) + ((cand[:, 2] - orbits.h[k]) ** 2)[:, None, None]
        inr = d2 <= r_com**2  # (N, n relay, n follower)
        pair = inr | np.roll(inr, n // 2, axis=2)
        score += los * (g_in[:, :, None] & pair).mean(axis=(1, 2))
    score /= max(1, len(ks))
    mid = 0.5 * (g[:2] + orbits.convoy_xy.mean(axis=0))
    order = np.lexsort((np.hypot(cand[:, 0] - mid[0], cand[:, 1] - mid[1]), cand[:, 2], -score))
    best: tuple[float, float, float, FloatArray] | None = None
    for i in order[: srch.top_k]:
        cov = _fine_coverage(umap, g, cand[i], radius, orbits, r_com, srch.circle_points, vis)
        key = (cov, -cand[i, 2], -float(np.hypot(*(cand[i, :2] - mid))))
        if best is None or key > best[:3]:
            best = (*key, cand[i])
    assert best is not None
    p = best[3]
    return RelayPoint(float(p[0]), float(p[1]), float(p[2]), float(radius), float(best[0]),
                      (float(g[0]), float(g[1]), float(g[2])), route_name)


def _fine_coverage(umap: Any, g: FloatArray, centre: FloatArray, radius: float,
                   orbits: FollowerOrbits, r_com: float, n: int, vis: VisibleFn) -> float:
    relay = _circle(centre[None, 0], centre[None, 1], centre[None, 2], np.array([radius]), n)[0]
    g_ok = vis(umap, g, relay, r_com)
    k = np.flatnonzero(orbits.ok)
    orb = _circle(orbits.cx[k], orbits.cy[k], orbits.h[k], orbits.r[k], n)  # (K', n, 3)
    total = 0.0
    for j in range(n):
        if not g_ok[j]:
            continue
        f = vis(umap, relay[j], orb.reshape(-1, 3), r_com).reshape(len(k), n)
        pair = f | np.roll(f, n // 2, axis=1)  # either of two followers half an orbit apart
        total += pair.sum()
    # samples with no feasible orbit count as not covered
    return float(total / (n * n * len(orbits.ok)))


# --- how often is the whole chain connected ------------------------------------------------
@dataclass(frozen=True, slots=True)
class ChainStats:
    samples: int
    connected_with_relay: float
    connected_direct: float  # GCS - UAV - convoy (or GCS - convoy) without an intermediate relay
    connected_midpoint_relay: float  # the paper's relay at the GCS-convoy midpoint
    followers_see_convoy: float  # at least one follower has LOS+range to the convoy

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


def _connected(nodes: list[FloatArray], link: Callable[[FloatArray, FloatArray], bool]) -> bool:
    """Is node 0 (GCS) connected to node -1 (convoy)?"""
    n = len(nodes)
    seen, frontier = {0}, [0]
    while frontier:
        a = frontier.pop()
        for b in range(n):
            if b not in seen and link(nodes[a], nodes[b]):
                if b == n - 1:
                    return True
                seen.add(b)
                frontier.append(b)
    return False


def chain_connectivity(umap: Any, gcs_xyz: tuple[float, float, float], orbits: FollowerOrbits,
                       params: Params, relay: RelayPoint | None, *, midpoint_height_m: float | None = None,
                       phase_runs: int = 8, visible: VisibleFn | None = None) -> ChainStats:
    """Ideal flight: followers on their desired orbits at v0, pi apart; relay on its circle.

    The result depends on where on their circles everybody happens to be, so it is the mean
    over ``phase_runs`` flights with different (fixed, seeded) starting phases.
    """
    vis = visible or _visible()
    r_com = params.feasible.r_com_max_m
    v0 = params.uav.v0_m_s
    ant = params.feasible.convoy_antenna_height_m
    g = np.asarray(gcs_xyz, dtype=float)

    def link(a: FloatArray, b: FloatArray) -> bool:
        return bool(vis(umap, a, b[None, :], r_com)[0])

    mid_h = midpoint_height_m or (relay.height_m if relay else float(umap.max_height_m) + params.orbit.eps2_m)
    r_l = relay.radius_m if relay else params.orbit.r_d_m
    starts = np.random.default_rng(0).uniform(0.0, 2 * math.pi, size=(max(1, phase_runs), 2))
    starts[0] = 0.0
    res = np.zeros((len(starts), 4, len(orbits.t_s)), dtype=bool)
    for run, (th0, phi0) in enumerate(starts):
        for k, t in enumerate(orbits.t_s):
            convoy = np.array([*orbits.convoy_xy[k], ant])
            followers: list[FloatArray] = []
            if orbits.ok[k]:
                th = th0 + v0 / max(orbits.r[k], 1.0) * t
                for ph in (th, th + params.mission.desired_separation_rad):
                    followers.append(np.array([orbits.cx[k] + orbits.r[k] * math.cos(ph),
                                               orbits.cy[k] + orbits.r[k] * math.sin(ph), orbits.h[k]]))
            phi = phi0 + v0 / r_l * t
            res[run, 0, k] = _connected([g, *followers, convoy], link)
            res[run, 3, k] = any(link(f, convoy) for f in followers)
            if relay is not None:
                rp = np.array([relay.x_m + r_l * math.cos(phi), relay.y_m + r_l * math.sin(phi), relay.height_m])
                res[run, 1, k] = _connected([g, rp, *followers, convoy], link)
            mxy = 0.5 * (g[:2] + orbits.convoy_xy[k])
            mp = np.array([mxy[0] + r_l * math.cos(phi), mxy[1] + r_l * math.sin(phi), mid_h])
            res[run, 2, k] = _connected([g, mp, *followers, convoy], link)
    frac = res.mean(axis=(0, 2))
    return ChainStats(len(orbits.t_s), float(frac[1]) if relay else float("nan"), float(frac[0]),
                      float(frac[2]), float(frac[3]))
