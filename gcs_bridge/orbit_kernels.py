# mypy: disable-error-code="no-untyped-def"
"""Compiled (numba) kernels of the desired-orbit search (paper Eq. 4), on top of the
section kernels of :mod:`gcs_bridge.feasible_kernels`. Pure functions of arrays; no I/O.

The cross-section at height h is the stepped star polygon: section k spans its sector
``[(k - 1/2) d, (k + 1/2) d]`` at radius ``rho[k] = min(R(h), (h - za) / M_k)`` (all buildings in
range are below the heights scanned), arcs replaced by chords so the polygon lies inside.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .feasible_kernels import (
    _TWO_PI,
    CENTRE_INSCRIBED,
    NO_HEIGHT,
    TOO_TALL,
    _wrap,
    horizon_slopes,
    tallest_in_disc,
)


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


@njit(cache=True, nogil=True)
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
