"""Lyapunov vector field guidance (LVFG), the paper's baseline (its refs. [26], [27], [30]).

A decoupled one-step feedback law, behind the same :class:`companion.guidance.Guidance`
interface as the NMPC:

- heading: the standoff vector field of Lawrence/Frew about the orbit centre,
  ``v_d = -v/(r (r^2 + r_d^2)) * [x (r^2 - r_d^2) + 2 r r_d y, y (r^2 - r_d^2) - 2 r r_d x]``
  (counter-clockwise, the NMPC's orbit direction), plus the centre's own velocity (moving
  convoy); the turn rate is the field's course rate plus a proportional course error term;
- speed: phase keeping with the pair UAV, ``u_v = v0 (1 + k_phase (Delta_d - Delta))`` where
  Delta is this UAV's phase lead over the pair about the orbit centre;
- flight-path angle: ``gamma_d = atan(k_h (h_d - z) / v)`` within the gamma limit, and a
  path-angle rate proportional to ``gamma_d - gamma``;
- no-fly zones (not in the paper's LVFG; :func:`zone_limited_course`): near a zone the
  field's course is turned so that it never points further into the zone than a limit
  that closes from "anything" two turn radii out to "along the edge" at the edge and
  "straight out" inside, so the approach and the NMPC's fallback, which fly this law, go
  round a zone instead of through it.

All commands are clamped to the Table I limits. The "plan" is the law rolled out over the
horizon through the Euler model with each stage's orbit, so the pair UAV gets a prediction
whichever law flies.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from companion.frames import wrap_pi_scalar
from companion.guidance import (
    FloatArray,
    GuidanceCounters,
    GuidanceInput,
    GuidanceOutput,
    GuidanceStatus,
    NoFlyZone,
    Plan,
    check_input,
    command_from_plan,
)
from companion.model import (
    ICHI,
    IGAMMA,
    IV,
    IX,
    IY,
    IZ,
    NU,
    NX,
    clamp_controls,
    discrete_step,
    state_vector,
)
from companion.params import Params


@dataclass(frozen=True, slots=True)
class LvfgGains:
    """Feedback gains of the baseline (not in the paper's Table I; tuned once, documented in
    docs/guidance.md)."""

    k_chi_1_s: float = 1.5  # course error -> turn rate
    k_phase: float = 0.5  # phase error (rad) -> relative speed change
    k_h_1_s: float = 0.25  # height error -> climb rate
    k_gamma_1_s: float = 1.5  # path-angle error -> path-angle rate
    max_centre_speed_m_s: float = 10.0  # orbit-centre motion fed forward at most this fast

    def __post_init__(self) -> None:
        for name in ("k_chi_1_s", "k_phase", "k_h_1_s", "k_gamma_1_s", "max_centre_speed_m_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"LVFG gain {name} must be finite and >= 0, got {v}")


def field_velocity(rel_xy: FloatArray, r_d: float, speed: float) -> FloatArray:
    """The Lyapunov vector field (2,) at position ``rel_xy`` relative to the centre."""
    x, y = float(rel_xy[0]), float(rel_xy[1])
    r = math.hypot(x, y)
    if r < 1e-6:
        return np.array([speed, 0.0])
    a = -speed / (r * (r * r + r_d * r_d))
    return np.array(
        [a * (x * (r * r - r_d * r_d) + 2.0 * r * r_d * y), a * (y * (r * r - r_d * r_d) - 2.0 * r * r_d * x)]
    )


# the band of zone_limited_course, in turn radii at full turn rate (chosen on the held-out
# routes: 1 and 1.5 entered 6 and 1 zones, 3 entered 1, 2 none; docs/guidance.md)
ZONE_BAND_TURNS = 2.0
# a UAV heading within this of a zone's centre goes round on the field's side (its own
# side is a coin toss there); one tick's full-rate turn (0.3 rad) leaves it, so the side
# cannot flip from tick to tick as a wider window let it (measured: a zone entered)
ZONE_TIE_RAD = 0.05


def zone_limited_course(
    xy_m: FloatArray, course_rad: float, own_course_rad: float, zones: tuple[NoFlyZone, ...],
    band_m: float, buffer_m: float,
) -> float:
    """``course_rad`` at ``xy_m``, turned away from the zones.

    For each zone, with the outward normal n at the UAV and its clearance d (distance to
    the edge, < 0 inside), the course may point at most ``lim(d)`` away from n:
    ``lim = pi/2 (1 + s)``, ``s = clip((d - buffer) / band, -1, 1)``: pi (no limit) from
    ``buffer + band`` out, pi/2 (along the edge) at ``buffer``, 0 (straight out) at
    ``buffer - band``. A course beyond the limit is set to it, on the side of n the UAV's
    own course ``own_course_rad`` is on (the field's within ``ZONE_TIE_RAD`` of straight
    at the centre): the shortest turn from there to it never sweeps through the zone, and
    the side does not flip between ticks as the field's would when it points at the zone's
    centre (measured: always the field's side entered zones).
    Zones are taken farthest first, so the nearest has the last word. An unlimited course
    is returned as given.
    """
    if not zones or band_m <= 0:
        return course_rad
    x, y = float(xy_m[0]), float(xy_m[1])
    dist = [(math.hypot(x - z.centre_x_m, y - z.centre_y_m) - z.radius_m, z) for z in zones]
    chi, limited = course_rad, False
    for d, z in sorted(dist, key=lambda t: -t[0]):
        if d >= buffer_m + band_m:
            continue
        s = min(max((d - buffer_m) / band_m, -1.0), 1.0)
        lim = 0.5 * math.pi * (1.0 + s)
        normal = math.atan2(y - z.centre_y_m, x - z.centre_x_m)
        rel = wrap_pi_scalar(chi - normal)
        if abs(rel) <= lim:
            continue
        own = wrap_pi_scalar(own_course_rad - normal)
        side = own if abs(own) < math.pi - ZONE_TIE_RAD else rel
        chi, limited = normal + (lim if side >= 0 else -lim), True
    return wrap_pi_scalar(chi) if limited else course_rad


class Lvfg:
    """LVFG for one UAV. ``avoid_zones=False`` flies the paper's law, which ignores no-fly
    zones (for measurement only)."""

    name = "lvfg"

    def __init__(
        self,
        params: Params,
        *,
        horizon: int | None = None,
        gains: LvfgGains | None = None,
        timer: Callable[[], float] = time.perf_counter,
        avoid_zones: bool = True,
    ) -> None:
        self._p = params
        self._avoid = avoid_zones
        self._n = int(horizon if horizon is not None else params.nmpc.horizon)
        if self._n < 1:
            raise ValueError(f"horizon must be >= 1, got {self._n}")
        self._ts = params.nmpc.ts_s
        self._g = gains or LvfgGains()
        self._timer = timer
        self.counters = GuidanceCounters()

    @property
    def horizon(self) -> int:
        return self._n

    @property
    def ts_s(self) -> float:
        return self._ts

    def reset(self) -> None:
        self.counters = GuidanceCounters()

    def not_flown(self) -> None:
        """(Nothing kept between steps: LVFG needs no telling.)"""

    def control(
        self,
        x: FloatArray,
        centre_xy: FloatArray,
        centre_vel_xy: FloatArray,
        height_m: float,
        r_d: float,
        pair_xy: FloatArray | None,
        zones: tuple[NoFlyZone, ...] = (),
    ) -> FloatArray:
        """The law at one state: u = (u_v, u_wchi, u_wgamma), clamped to Table I, the course
        turned away from ``zones`` (:func:`zone_limited_course`)."""
        uav, g = self._p.uav, self._g
        v = max(float(x[IV]), 1.0)
        rel = x[IX : IY + 1] - centre_xy
        # speed: phase keeping with the pair
        u_v = uav.v0_m_s
        if pair_xy is not None:
            relp = pair_xy - centre_xy
            lead = (math.atan2(rel[1], rel[0]) - math.atan2(relp[1], relp[0])) % (2.0 * math.pi)
            u_v = uav.v0_m_s * (1.0 + g.k_phase * (self._p.mission.desired_separation_rad - lead))
        # heading: vector field (+ centre motion), course rate feed-forward + feedback
        vh = v * math.cos(float(x[IGAMMA]))
        chi = float(x[ICHI])
        band, buf = self._zone_band(vh)

        def course(rel_xy: FloatArray, xy: FloatArray) -> float:
            vd = field_velocity(rel_xy, r_d, vh) + centre_vel_xy
            return zone_limited_course(xy, math.atan2(vd[1], vd[0]), chi, zones, band, buf)

        xy = x[IX : IY + 1]
        chi_d = course(rel, xy)
        h = 0.05
        here = np.array([math.cos(chi), math.sin(chi)]) * vh
        chi_d_dot = wrap_pi_scalar(course(rel + h * (here - centre_vel_xy), xy + h * here) - chi_d) / h
        u_w = chi_d_dot + g.k_chi_1_s * wrap_pi_scalar(chi_d - chi)
        # flight-path angle for height
        gam_max = uav.gamma_max_rad
        gamma_d = float(np.clip(math.atan(g.k_h_1_s * (height_m - float(x[IZ])) / v), -gam_max, gam_max))
        u_g = g.k_gamma_1_s * (gamma_d - float(x[IGAMMA]))
        return clamp_controls(np.array([u_v, u_w, u_g]), uav)

    def _zone_band(self, speed_m_s: float) -> tuple[float, float]:
        """(band, buffer) of :func:`zone_limited_course` at this speed: two turn radii at
        full turn rate, and half a tick's flight (the course is held for a tick)."""
        return (ZONE_BAND_TURNS * speed_m_s / self._p.uav.w_chi_max_rad_s, 0.5 * speed_m_s * self._ts)

    def _loiter_turn(self, x: FloatArray, radius_m: float, zones: tuple[NoFlyZone, ...]) -> FloatArray:
        """No orbit: the nominal loiter turn, unless it points into a zone (then the course
        law towards the zone's limit), path angle levelled."""
        uav = self._p.uav
        w = uav.v0_m_s / radius_m
        chi = float(x[ICHI])
        vh = max(float(x[IV]), 1.0) * math.cos(float(x[IGAMMA]))
        band, buf = self._zone_band(vh)
        turn = wrap_pi_scalar(zone_limited_course(x[IX : IY + 1], chi, chi, zones, band, buf) - chi)
        if turn != 0.0:
            w = self._g.k_chi_1_s * turn
        return clamp_controls(np.array([uav.v0_m_s, w, -self._g.k_gamma_1_s * float(x[IGAMMA])]), uav)

    def step(self, inp: GuidanceInput) -> GuidanceOutput:
        t0 = self._timer()
        c = self.counters
        c.ticks += 1
        cen, hgt, filled = check_input(inp, self._n)
        c.orbit_filled += filled
        n, ts, uav = self._n, self._ts, self._p.uav
        x0 = state_vector(inp.state)
        states = np.empty((n + 1, NX))
        controls = np.empty((n, NU))
        states[0] = x0
        zones = inp.no_fly if self._avoid else ()
        if not np.all(np.isfinite(hgt)):
            # no orbit anywhere: nominal loiter turn, level out the path angle
            c.no_orbit += 1
            for k in range(n):
                controls[k] = self._loiter_turn(states[k], inp.radius_m, zones)
                states[k + 1] = discrete_step(states[k], controls[k], uav, ts, "lag_simpson")
            status, detail = GuidanceStatus.NO_ORBIT, "no valid orbit: nominal loiter turn"
        else:
            pair_xy = None
            if inp.pair is not None:
                times = inp.state.stamp_s + ts * np.arange(n + 1)
                pair_xy = inp.pair.positions_at(times)[:, 0:2]
            for k in range(n):
                vel = (cen[k + 1] - cen[k]) / ts
                sp = float(np.hypot(vel[0], vel[1]))
                if sp > self._g.max_centre_speed_m_s:  # an orbit jump, not motion
                    vel = vel * (self._g.max_centre_speed_m_s / sp)
                pk = None if pair_xy is None else pair_xy[k]
                controls[k] = self.control(states[k], cen[k], vel, float(hgt[k]), inp.radius_m, pk, zones)
                states[k + 1] = discrete_step(states[k], controls[k], uav, ts, "lag_simpson")
            status, detail = GuidanceStatus.OK, ""
            c.ok += 1
        plan = Plan(stamp_s=inp.state.stamp_s, ts_s=ts, states=states, controls=controls)
        dt = self._timer() - t0
        c.solve_time_s.append(dt)
        return GuidanceOutput(
            plan=plan,
            command=command_from_plan(states, controls),
            status=status,
            solve_time_s=dt,
            detail=detail,
        )
