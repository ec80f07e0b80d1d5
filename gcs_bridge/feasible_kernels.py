# mypy: disable-error-code="no-untyped-def"
"""Compiled (numba) geometry kernels behind :mod:`gcs_bridge.feasible` and
:mod:`gcs_bridge.orbit`. Pure functions of arrays; no I/O. Angles in radians, lengths in m.

Sections: ``n`` azimuth sections, section ``k`` centred on azimuth ``k * 2 pi / n`` (from east,
counter-clockwise) and standing for the sector ``[(k - 1/2) d, (k + 1/2) d)``.

Two ways to summarise the buildings a section sees (``mode``):
- ``MODE_RAY`` (the paper's sampling): the vertical cross-section along the central azimuth;
  a wall counts at the distance where that ray crosses it.
- ``MODE_SECTOR`` (conservative): a wall counts at its nearest point inside the whole
  sector, so nothing between two sampled azimuths is missed and the area is a subset of
  the true one above the convoy antenna.

Per section the area is described by blockers ``(a, h)``: a building (taller than the convoy
antenna at ``za``) first met at horizontal distance ``a``. A point at horizontal distance
``s`` and height ``z`` in the section is shadowed by it iff ``s > a * max(1, (z - za) /
(h - za))`` (the line from the antenna over the roof edge), so the visible distance at height
``z`` is ``rho(z) = min(R(z), min_k a_k * max(1, (z - za) / (h_k - za)))`` with ``R`` the
range circle. Above every building that is ``min(R, (z - za) / M)``, ``M = max_k (h_k - za) /
a_k`` being the section's horizon slope.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

MODE_RAY = 0
MODE_SECTOR = 1
CENTRE_MEAN = 0
CENTRE_INSCRIBED = 1

# reason codes of the orbit kernel
OK = 0
NO_HEIGHT = 1
TOO_TALL = 2
# (inside-building / outside-map / not-finite are decided before the kernel)

_TWO_PI = 2.0 * math.pi


@njit(cache=True, inline="always")
def _wrap(a: float) -> float:
    return (a + math.pi) % _TWO_PI - math.pi


@njit(cache=True, inline="always")
def _seg_dist(px: float, py: float, ax: float, ay: float, bx: float, by: float) -> float:
    dx, dy = bx - ax, by - ay
    ll = dx * dx + dy * dy
    t = 0.0
    if ll > 0.0:
        t = ((px - ax) * dx + (py - ay) * dy) / ll
        t = min(1.0, max(0.0, t))
    qx, qy = ax + t * dx - px, ay + t * dy - py
    return math.sqrt(qx * qx + qy * qy)


@njit(cache=True, inline="always")
def _cell_range(c: float, r: float, g0: float, cs: float, n: int) -> tuple[int, int]:
    i0 = int(math.floor((c - r - g0) / cs))
    i1 = int(math.floor((c + r - g0) / cs))
    return max(i0, 0), min(i1, n - 1)


@njit(cache=True)
def tallest_in_disc(cx, cy, r, x0, y0, x1, y1, eh, gx0, gy0, cs, nx, ny, cstart, cedges, chmax):
    """Tallest building with a wall within horizontal distance ``r`` of (cx, cy)."""
    best = 0.0
    ix0, ix1 = _cell_range(cx, r, gx0, cs, nx)
    iy0, iy1 = _cell_range(cy, r, gy0, cs, ny)
    for iy in range(iy0, iy1 + 1):
        ylo = gy0 + iy * cs
        for ix in range(ix0, ix1 + 1):
            k = iy * nx + ix
            if chmax[k] <= best:
                continue
            xlo = gx0 + ix * cs
            fx = max(abs(cx - xlo), abs(cx - xlo - cs))
            fy = max(abs(cy - ylo), abs(cy - ylo - cs))
            if fx * fx + fy * fy <= r * r:  # whole cell inside the disc
                best = chmax[k]
                continue
            nxd = max(xlo - cx, 0.0, cx - xlo - cs)
            nyd = max(ylo - cy, 0.0, cy - ylo - cs)
            if nxd * nxd + nyd * nyd > r * r:
                continue
            for j in range(cstart[k], cstart[k + 1]):
                e = j  # cell-ordered wall arrays
                if eh[e] <= best:
                    break  # tallest first
                if _seg_dist(cx, cy, x0[e], y0[e], x1[e], y1[e]) <= r:
                    best = eh[e]
    return best


@njit(cache=True, inline="always")
def fast_atan2(y: float, x: float) -> float:
    """atan2 to about 1e-5 rad (a minimax polynomial), several times cheaper than libm's."""
    ax, ay = abs(x), abs(y)
    mx = max(ax, ay)
    if mx == 0.0:
        return 0.0
    a = min(ax, ay) / mx
    s = a * a
    r = ((-0.0464964749 * s + 0.15931422) * s - 0.327622764) * s * a + a
    if ay > ax:
        r = 1.5707963267948966 - r
    if x < 0.0:
        r = math.pi - r
    if y < 0.0:
        r = -r
    return r


@njit(cache=True, inline="always")
def _wall_dists(buf, cx, cy, n, mode, ax, ay, bx, by, cosv, sinv, ux, uy):
    """Distances at which the sections see a front-facing wall a -> b (convoy on its right).

    Writes ``buf[i]`` for section ``(k0 + i) % n`` and returns ``(k0, count)``; inf where a
    ray misses. Trig-free apart from three cheap atan2: along a section azimuth ``t`` the
    wall is at ``dperp / (u(t) . normal)``."""
    d = _TWO_PI / n
    tb = fast_atan2(by - cy, bx - cx)
    ta = fast_atan2(ay - cy, ax - cx)
    span = (ta - tb) % _TWO_PI
    ex, ey = bx - ax, by - ay
    el = math.sqrt(ex * ex + ey * ey)
    nxv, nyv = -ey / el, ex / el  # unit normal from the convoy towards the wall
    dperp = (ax - cx) * nxv + (ay - cy) * nyv
    lo, hi = tb, tb + span
    if mode == MODE_RAY:
        k0 = int(math.ceil(lo / d))
        k1 = int(math.floor(hi / d))
        cnt = min(max(k1 - k0 + 1, 0), buf.shape[0])
        for i in range(cnt):
            kk = (k0 + i) % n
            c = ux[kk] * nxv + uy[kk] * nyv
            buf[i] = dperp / c if c > 1e-12 else np.inf
        return k0, cnt
    tf = tb + _wrap(fast_atan2(nyv, nxv) - tb)
    da = math.sqrt((ax - cx) ** 2 + (ay - cy) ** 2)
    db = math.sqrt((bx - cx) ** 2 + (by - cy) ** 2)
    k0 = int(math.floor(lo / d + 0.5))
    k1 = int(math.floor(hi / d + 0.5))
    cnt = min(max(k1 - k0 + 1, 0), buf.shape[0])
    for i in range(cnt):
        k = k0 + i
        kk = k % n
        slo = (k - 0.5) * d
        shi = (k + 0.5) * d
        # nearest point of the wall inside the sector: the foot of the perpendicular if
        # it is inside, else the end (of the sector or of the wall) nearer to the foot
        if tf < slo or tf < lo:
            if lo >= slo:
                a = db
            else:
                c = cosv[2 * kk] * nxv + sinv[2 * kk] * nyv
                a = dperp / c if c > 1e-12 else np.inf
        elif tf > shi or tf > hi:
            if hi <= shi:
                a = da
            else:
                c = cosv[2 * kk + 1] * nxv + sinv[2 * kk + 1] * nyv
                a = dperp / c if c > 1e-12 else np.inf
        else:
            a = dperp
        buf[i] = a
    return k0, cnt


@njit(cache=True)
def horizon_slopes(cx, cy, za, r, n, mode, tau, tables, x0, y0, x1, y1, eh, gx0, gy0, cs, nx, ny, cstart,
                   cedges, chmax):
    """Per-section horizon slope M_k = max (h - za) / a over walls within range.

    ``x0 .. eh`` are the cell-ordered wall arrays (tallest first in each cell). Walls with
    slope below ``tau`` are skipped (they cannot bind above the heights the caller scans),
    and since a cell lists its walls tallest first, the rest of a cell is skipped at once."""
    m = np.zeros(n)
    buf = np.empty(n // 2 + 3)
    cosv, sinv, ux, uy = tables
    ix0, ix1 = _cell_range(cx, r, gx0, cs, nx)
    iy0, iy1 = _cell_range(cy, r, gy0, cs, ny)
    for iy in range(iy0, iy1 + 1):
        ylo = gy0 + iy * cs
        for ix in range(ix0, ix1 + 1):
            k = iy * nx + ix
            hc = chmax[k] - za
            if hc <= 0.0:
                continue
            xlo = gx0 + ix * cs
            nxd = max(xlo - cx, 0.0, cx - xlo - cs)
            nyd = max(ylo - cy, 0.0, cy - ylo - cs)
            dc = math.sqrt(nxd * nxd + nyd * nyd)
            if dc > r:
                continue
            floor_h = max(tau * dc, 0.0)
            for j in range(cstart[k], cstart[k + 1]):
                he = eh[j] - za
                if he <= floor_h:
                    break  # tallest first: nothing lower in this cell can bind
                ax, ay, bx, by = x0[j], y0[j], x1[j], y1[j]
                # front-facing only: convoy on the right of a -> b
                if (bx - ax) * (cy - ay) - (by - ay) * (cx - ax) >= 0.0:
                    continue
                dmin = _seg_dist(cx, cy, ax, ay, bx, by)
                if dmin > r or he <= tau * dmin:
                    continue
                k0, cnt = _wall_dists(buf, cx, cy, n, mode, ax, ay, bx, by, cosv, sinv, ux, uy)
                for i in range(cnt):
                    a = buf[i]
                    if a <= r:
                        sl = he / max(a, 1e-9)
                        kk = (k0 + i) % n
                        if sl > m[kk]:
                            m[kk] = sl
    return m


@njit(cache=True)
def section_blockers(cx, cy, za, r, n, mode, cosv, sinv, ux, uy, x0, y0, x1, y1, eh, gx0, gy0, cs, nx, ny,
                     cstart, cedges):
    """All (section, distance, height) wall hits within range, for a full FeasibleArea."""
    buf = np.empty(n // 2 + 3)
    cap = 4096
    ks = np.empty(cap, dtype=np.int64)
    aa = np.empty(cap)
    hh = np.empty(cap)
    cntt = 0
    ix0, ix1 = _cell_range(cx, r, gx0, cs, nx)
    iy0, iy1 = _cell_range(cy, r, gy0, cs, ny)
    for iy in range(iy0, iy1 + 1):
        for ix in range(ix0, ix1 + 1):
            k = iy * nx + ix
            for j in range(cstart[k], cstart[k + 1]):
                e = j  # cell-ordered wall arrays
                if eh[e] <= za:
                    continue
                ax, ay, bx, by = x0[e], y0[e], x1[e], y1[e]
                if (bx - ax) * (cy - ay) - (by - ay) * (cx - ax) >= 0.0:
                    continue
                if _seg_dist(cx, cy, ax, ay, bx, by) > r:
                    continue
                k0, cnt = _wall_dists(buf, cx, cy, n, mode, ax, ay, bx, by, cosv, sinv, ux, uy)
                for i in range(cnt):
                    if buf[i] <= r:
                        if cntt == cap:
                            cap *= 2
                            ks2 = np.empty(cap, dtype=np.int64)
                            aa2 = np.empty(cap)
                            hh2 = np.empty(cap)
                            ks2[:cntt] = ks[:cntt]
                            aa2[:cntt] = aa[:cntt]
                            hh2[:cntt] = hh[:cntt]
                            ks, aa, hh = ks2, aa2, hh2
                        ks[cntt] = (k0 + i) % n
                        aa[cntt] = max(buf[i], 1e-9)
                        hh[cntt] = eh[e]
                        cntt += 1
    return ks[:cntt], aa[:cntt], hh[:cntt]


@njit(cache=True)
def _clearance(px, py, cx, cy, rho, n, cosv, sinv, stop2=-1.0, start=0):
    """Signed clearance of (px, py) in the stepped star polygon: distance to the nearest
    boundary segment, negative if outside. Section k spans its sector at radius rho[k];
    its chord (arc replaced by the chord, so conservative) and the radial step to section
    k + 1 are its two boundary segments.

    Stops early (returning a value <= sqrt(stop2)) once some segment is within
    sqrt(stop2); scans from section ``start``. Returns (clearance, nearest section)."""
    d = _TWO_PI / n
    ang = math.atan2(py - cy, px - cx)
    k = int(math.floor(ang / d + 0.5)) % n
    rr = math.hypot(px - cx, py - cy)
    chord = rho[k] * math.cos(d / 2.0) / max(math.cos(_wrap(ang - k * d)), 1e-12)
    inside = rr <= chord
    if not inside and stop2 >= 0.0:
        return -1.0, start
    best = np.inf
    kbest = start
    for i in range(n):
        k = (start + i) % n
        c1, s1 = cosv[2 * k + 1], sinv[2 * k + 1]
        r0 = rho[k]
        r1 = rho[(k + 1) % n]
        ax, ay = cx + r0 * cosv[2 * k] - px, cy + r0 * sinv[2 * k] - py
        bx, by = cx + r0 * c1 - px, cy + r0 * s1 - py
        dx, dy = bx - ax, by - ay
        ll = dx * dx + dy * dy
        t = 0.0
        if ll > 0.0:
            t = min(1.0, max(0.0, -(ax * dx + ay * dy) / ll))
        qx, qy = ax + t * dx, ay + t * dy
        d2 = qx * qx + qy * qy
        ex, ey = (r1 - r0) * c1, (r1 - r0) * s1
        ll = ex * ex + ey * ey
        t = 0.0
        if ll > 0.0:
            t = min(1.0, max(0.0, -(bx * ex + by * ey) / ll))
        qx, qy = bx + t * ex, by + t * ey
        d2 = min(d2, qx * qx + qy * qy)
        if d2 < best:
            best = d2
            kbest = k
            if best <= stop2:
                break
    v = math.sqrt(best)
    return (v if inside else -v), kbest


@njit(cache=True)
def _climb(cx, cy, sx, sy, rho, n, cosv, sinv, step0, need):
    """Hill-climb the clearance from (sx, sy) with 8-direction moves of halving steps; stop
    as soon as the clearance reaches ``need`` (pass inf to climb to the top)."""
    bx, by = sx, sy
    bc, kb = _clearance(bx, by, cx, cy, rho, n, cosv, sinv)
    step = step0
    while step >= 0.25:
        moved = True
        while moved:
            if bc >= need:
                return bx, by, bc
            moved = False
            for di in range(8):
                ang = di * math.pi / 4.0
                qx, qy = bx + step * math.cos(ang), by + step * math.sin(ang)
                qc, kq = _clearance(qx, qy, cx, cy, rho, n, cosv, sinv, bc * bc if bc > 0.0 else -1.0, kb)
                if qc > bc:
                    bx, by, bc, kb = qx, qy, qc, kq
                    moved = True
        step *= 0.5
    return bx, by, bc


@njit(cache=True)
def section_tables(n):
    """cos/sin of the sector edges (2n: k -/+ 1/2) and of the section azimuths (n)."""
    d = _TWO_PI / n
    cosv = np.empty(2 * n)
    sinv = np.empty(2 * n)
    ux = np.empty(n)
    uy = np.empty(n)
    for k in range(n):
        cosv[2 * k] = math.cos((k - 0.5) * d)
        sinv[2 * k] = math.sin((k - 0.5) * d)
        cosv[2 * k + 1] = math.cos((k + 0.5) * d)
        sinv[2 * k + 1] = math.sin((k + 0.5) * d)
        ux[k] = math.cos(k * d)
        uy[k] = math.sin(k * d)
    return cosv, sinv, ux, uy


@njit(cache=True)
def _fits(px, py, cx, cy, rho, n, cosv, sinv, r_d):
    """Whether the circle of radius r_d about (px, py) lies inside the stepped polygon."""
    d = _TWO_PI / n
    ang = math.atan2(py - cy, px - cx)
    k = int(math.floor(ang / d + 0.5)) % n
    rr = math.hypot(px - cx, py - cy)
    chord = rho[k] * math.cos(d / 2.0) / max(math.cos(_wrap(ang - k * d)), 1e-12)
    if rr > chord:
        return False
    r2 = r_d * r_d
    for k in range(n):
        c1, s1 = cosv[2 * k + 1], sinv[2 * k + 1]
        r0 = rho[k]
        r1 = rho[(k + 1) % n]
        ax, ay = cx + r0 * cosv[2 * k] - px, cy + r0 * sinv[2 * k] - py
        bx, by = cx + r0 * c1 - px, cy + r0 * s1 - py
        # chord a-b
        dx, dy = bx - ax, by - ay
        ll = dx * dx + dy * dy
        t = 0.0
        if ll > 0.0:
            t = min(1.0, max(0.0, -(ax * dx + ay * dy) / ll))
        qx, qy = ax + t * dx, ay + t * dy
        if qx * qx + qy * qy < r2:
            return False
        # radial step b-q at the sector edge
        ex, ey = (r1 - r0) * c1, (r1 - r0) * s1
        ll = ex * ex + ey * ey
        t = 0.0
        if ll > 0.0:
            t = min(1.0, max(0.0, -(bx * ex + by * ey) / ll))
        qx, qy = bx + t * ex, by + t * ey
        if qx * qx + qy * qy < r2:
            return False
    return True


@njit(cache=True)
def orbit_scan(cx, cy, za, r, n, m, h0, h_max, dh, r_d, centre_mode, cosv, sinv, ux, uy):
    """Lowest height from ``h0`` in steps of ``dh`` where a circle of radius ``r_d`` about the
    centre fits in the section polygon (slopes ``m``, all buildings below ``h0``).

    Returns (ok, centre_x, centre_y, height)."""
    d = _TWO_PI / n
    rho = np.empty(n)
    chord = math.cos(d / 2.0)
    area_need = math.pi * r_d * r_d
    r2 = r_d * r_d
    warm = False
    wx, wy = cx, cy
    nsteps = int(math.floor((h_max - h0) / dh + 1e-9)) + 1
    for i in range(nsteps):
        h = h0 + i * dh
        dz = h - za
        if dz >= r:
            break
        rr = math.sqrt(r * r - dz * dz)
        area = 0.0
        mx = 0.0
        my = 0.0
        for k in range(n):
            v = rr
            if m[k] > 0.0:
                v = min(rr, dz / m[k])
            rho[k] = v
            area += v * v
            mx += v * ux[k]
            my += v * uy[k]
        area *= 0.5 * math.sin(d)
        if area < area_need:
            continue
        px, py = cx + mx / n, cy + my / n
        if centre_mode == CENTRE_INSCRIBED:
            # warm start from the previous height's best point; cold starts (the mean and
            # the convoy) at the first height tried
            if warm:
                mpx, mpy = px, py
                px, py, clr = _climb(cx, cy, wx, wy, rho, n, cosv, sinv, 8.0, r_d)
                if clr < r_d:  # never worse than the paper's mean centre
                    mc, _ = _clearance(mpx, mpy, cx, cy, rho, n, cosv, sinv, r2, 0)
                    if mc >= r_d:
                        px, py, clr = mpx, mpy, mc
            else:
                px, py, clr = _climb(cx, cy, px, py, rho, n, cosv, sinv, 32.0, r_d)
                if clr < r_d:
                    qx, qy, qc = _climb(cx, cy, cx, cy, rho, n, cosv, sinv, 32.0, r_d)
                    if qc > clr:
                        px, py, clr = qx, qy, qc
                warm = True
            wx, wy = px, py
            if clr >= r_d:
                # the largest inscribed circle's centre at this height
                px, py, clr = _climb(cx, cy, px, py, rho, n, cosv, sinv, 4.0, np.inf)
                return True, px, py, h
            continue
        # quick reject on the chord midpoints (the paper's boundary-point test), then all
        bad = False
        for k in range(n):
            vx = cx + rho[k] * chord * ux[k] - px
            vy = cy + rho[k] * chord * uy[k] - py
            if vx * vx + vy * vy < r2:
                bad = True
                break
        if bad:
            continue
        if _fits(px, py, cx, cy, rho, n, cosv, sinv, r_d):
            return True, px, py, h
    return False, np.nan, np.nan, np.nan


@njit(cache=True)
def _orbit_one(i, xy, za, r, n, mode, h_min, h_max, dh, eps2, r_d, centre_mode, tables, out, code,
               x0, y0, x1, y1, eh, gx0, gy0, cs, nx, ny, cstart, cedges, chmax):
    cosv, sinv, ux, uy = tables
    cx, cy = xy[i, 0], xy[i, 1]
    hb = tallest_in_disc(cx, cy, r, x0, y0, x1, y1, eh, gx0, gy0, cs, nx, ny, cstart, cedges, chmax)
    out[i, 4] = hb
    h0 = max(h_min, hb + eps2)
    if h0 > h_max or h0 - za >= r:
        code[i] = TOO_TALL
        return
    tau = (h0 - za) / math.sqrt(r * r - (h0 - za) ** 2)
    m = horizon_slopes(cx, cy, za, r, n, mode, tau, tables, x0, y0, x1, y1, eh, gx0, gy0, cs, nx, ny, cstart,
                       cedges, chmax)
    ok, px, py, h = orbit_scan(cx, cy, za, r, n, m, h0, h_max, dh, r_d, centre_mode, cosv, sinv, ux, uy)
    if ok:
        out[i, 0] = px
        out[i, 1] = py
        out[i, 2] = h
        out[i, 3] = r_d
    else:
        code[i] = NO_HEIGHT


@njit(cache=True)
def orbits_batch(xy, skip, za, r, n, mode, h_min, h_max, dh, eps2, r_d, centre_mode, cosv, sinv, ux, uy,
                 x0, y0, x1, y1, eh, gx0, gy0, cs, nx, ny, cstart, cedges, chmax):
    """Desired orbits for (N, 2) positions: out (N, 5) = centre x, y, height, radius, tallest
    building in range; code (N,) = OK / NO_HEIGHT / TOO_TALL. ``skip`` rows stay NaN."""
    npos = xy.shape[0]
    tables = (cosv, sinv, ux, uy)
    out = np.full((npos, 5), np.nan)
    code = np.zeros(npos, dtype=np.int64)
    for i in range(npos):
        if not skip[i]:
            _orbit_one(i, xy, za, r, n, mode, h_min, h_max, dh, eps2, r_d, centre_mode, tables, out, code,
                       x0, y0, x1, y1, eh, gx0, gy0, cs, nx, ny, cstart, cedges, chmax)
    return out, code


@njit(cache=True, parallel=True)
def orbits_batch_par(xy, skip, za, r, n, mode, h_min, h_max, dh, eps2, r_d, centre_mode, cosv, sinv, ux, uy,
                     x0, y0, x1, y1, eh, gx0, gy0, cs, nx, ny, cstart, cedges, chmax):
    """:func:`orbits_batch` on numba threads."""
    npos = xy.shape[0]
    tables = (cosv, sinv, ux, uy)
    out = np.full((npos, 5), np.nan)
    code = np.zeros(npos, dtype=np.int64)
    for i in prange(npos):
        if not skip[i]:
            _orbit_one(i, xy, za, r, n, mode, h_min, h_max, dh, eps2, r_d, centre_mode, tables, out, code,
                       x0, y0, x1, y1, eh, gx0, gy0, cs, nx, ny, cstart, cedges, chmax)
    return out, code


@njit(cache=True)
def _blocked(cx, cy, cz, px, py, pz, x0, y0, x1, y1, eh, gx0, gy0, cs, nx, ny, cstart, cedges):
    dx, dy = px - cx, py - cy
    if dx * dx + dy * dy < 1e-18:
        return False
    ix0 = max(int(math.floor((min(cx, px) - gx0) / cs)), 0)
    ix1 = min(int(math.floor((max(cx, px) - gx0) / cs)), nx - 1)
    iy0 = max(int(math.floor((min(cy, py) - gy0) / cs)), 0)
    iy1 = min(int(math.floor((max(cy, py) - gy0) / cs)), ny - 1)
    ll = math.sqrt(dx * dx + dy * dy)
    half = cs * 0.7072
    for iy in range(iy0, iy1 + 1):
        ymid = gy0 + (iy + 0.5) * cs
        for ix in range(ix0, ix1 + 1):
            xmid = gx0 + (ix + 0.5) * cs
            # skip cells far from the segment's line
            if abs((xmid - cx) * dy - (ymid - cy) * dx) / ll > half:
                continue
            k = iy * nx + ix
            for j in range(cstart[k], cstart[k + 1]):
                e = j  # cell-ordered wall arrays
                ex, ey = x1[e] - x0[e], y1[e] - y0[e]
                den = dx * ey - dy * ex
                if abs(den) < 1e-15:
                    continue
                qx, qy = x0[e] - cx, y0[e] - cy
                t = (qx * ey - qy * ex) / den
                if t <= 0.0 or t >= 1.0:
                    continue
                u = (qx * dy - qy * dx) / den
                if u < 0.0 or u > 1.0:
                    continue
                if cz + t * (pz - cz) < eh[e]:
                    return True
    return False


@njit(cache=True)
def _visible_one(i, cx, cy, cz, pts, roof, r, out, x0, y0, x1, y1, eh, gx0, gy0, cs, nx, ny, cstart, cedges):
    px, py, pz = pts[i, 0], pts[i, 1], pts[i, 2]
    ddx, ddy, ddz = px - cx, py - cy, pz - cz
    if ddx * ddx + ddy * ddy + ddz * ddz > r * r or pz < 0.0 or pz < roof[i]:
        return
    out[i] = not _blocked(cx, cy, cz, px, py, pz, x0, y0, x1, y1, eh, gx0, gy0, cs, nx, ny, cstart, cedges)


@njit(cache=True)
def visible_batch(cx, cy, cz, pts, roof, r, x0, y0, x1, y1, eh, gx0, gy0, cs, nx, ny, cstart, cedges):
    """Exact LOS + range from (cx, cy, cz) to each point; ``roof`` = height of the tallest
    footprint containing each point (0 if none)."""
    out = np.zeros(pts.shape[0], dtype=np.bool_)
    for i in range(pts.shape[0]):
        _visible_one(i, cx, cy, cz, pts, roof, r, out, x0, y0, x1, y1, eh, gx0, gy0, cs, nx, ny, cstart, cedges)
    return out


@njit(cache=True, parallel=True)
def visible_batch_par(cx, cy, cz, pts, roof, r, x0, y0, x1, y1, eh, gx0, gy0, cs, nx, ny, cstart, cedges):
    """:func:`visible_batch` on numba threads."""
    out = np.zeros(pts.shape[0], dtype=np.bool_)
    for i in prange(pts.shape[0]):
        _visible_one(i, cx, cy, cz, pts, roof, r, out, x0, y0, x1, y1, eh, gx0, gy0, cs, nx, ny, cstart, cedges)
    return out
