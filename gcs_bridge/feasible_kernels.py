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
from numba import njit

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


@njit(cache=True)
def _wrap(a: float) -> float:
    return (a + math.pi) % _TWO_PI - math.pi


@njit(cache=True)
def _seg_dist(px: float, py: float, ax: float, ay: float, bx: float, by: float) -> float:
    dx, dy = bx - ax, by - ay
    ll = dx * dx + dy * dy
    t = 0.0
    if ll > 0.0:
        t = ((px - ax) * dx + (py - ay) * dy) / ll
        t = min(1.0, max(0.0, t))
    qx, qy = ax + t * dx - px, ay + t * dy - py
    return math.sqrt(qx * qx + qy * qy)


@njit(cache=True)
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


@njit(cache=True)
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


@njit(cache=True)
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
            j0, j1 = cstart[k], cstart[k + 1]
            if j0 == j1:
                continue
            # the segment's lowest point over this cell: walls no taller cannot block it
            # (walls are stored tallest first, so the cell's first wall is its tallest)
            xlo, ylo = xmid - 0.5 * cs, ymid - 0.5 * cs
            if pz >= cz:
                nxd = max(xlo - cx, 0.0, cx - xlo - cs)
                nyd = max(ylo - cy, 0.0, cy - ylo - cs)
                tz = min(math.sqrt(nxd * nxd + nyd * nyd) / ll, 1.0)
            else:
                fxd = max(abs(cx - xlo), abs(cx - xlo - cs))
                fyd = max(abs(cy - ylo), abs(cy - ylo - cs))
                tz = min(math.sqrt(fxd * fxd + fyd * fyd) / ll, 1.0)
            zlow = cz + tz * (pz - cz)
            for j in range(j0, j1):
                e = j  # cell-ordered wall arrays
                if eh[e] <= zlow:
                    break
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


@njit(cache=True, nogil=True)
def visible_batch(cx, cy, cz, pts, roof, r, x0, y0, x1, y1, eh, gx0, gy0, cs, nx, ny, cstart, cedges):
    """Exact LOS + range from (cx, cy, cz) to each point; ``roof`` = height of the tallest
    footprint containing each point (0 if none)."""
    out = np.zeros(pts.shape[0], dtype=np.bool_)
    for i in range(pts.shape[0]):
        _visible_one(i, cx, cy, cz, pts, roof, r, out, x0, y0, x1, y1, eh, gx0, gy0, cs, nx, ny, cstart, cedges)
    return out
