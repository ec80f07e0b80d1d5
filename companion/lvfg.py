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
  path-angle rate proportional to ``gamma_d - gamma``.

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


class Lvfg:
    """LVFG for one UAV."""

    name = "lvfg"

    def __init__(
        self,
        params: Params,
        *,
        horizon: int | None = None,
        gains: LvfgGains | None = None,
        timer: Callable[[], float] = time.perf_counter,
    ) -> None:
        self._p = params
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

    def control(
        self,
        x: FloatArray,
        centre_xy: FloatArray,
        centre_vel_xy: FloatArray,
        height_m: float,
        r_d: float,
        pair_xy: FloatArray | None,
    ) -> FloatArray:
        """The law at one state: u = (u_v, u_wchi, u_wgamma), clamped to Table I."""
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

        def course(rel_xy: FloatArray) -> float:
            vd = field_velocity(rel_xy, r_d, vh) + centre_vel_xy
            return math.atan2(vd[1], vd[0])

        chi_d = course(rel)
        h = 0.05
        here = np.array([math.cos(float(x[ICHI])), math.sin(float(x[ICHI]))]) * vh
        chi_d_dot = wrap_pi_scalar(course(rel + h * (here - centre_vel_xy)) - chi_d) / h
        u_w = chi_d_dot + g.k_chi_1_s * wrap_pi_scalar(chi_d - float(x[ICHI]))
        # flight-path angle for height
        gam_max = uav.gamma_max_rad
        gamma_d = float(np.clip(math.atan(g.k_h_1_s * (height_m - float(x[IZ])) / v), -gam_max, gam_max))
        u_g = g.k_gamma_1_s * (gamma_d - float(x[IGAMMA]))
        return clamp_controls(np.array([u_v, u_w, u_g]), uav)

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
        if not np.all(np.isfinite(hgt)):
            # no orbit anywhere: nominal loiter turn, level out the path angle
            c.no_orbit += 1
            for k in range(n):
                u = np.array([uav.v0_m_s, uav.v0_m_s / inp.radius_m, -self._g.k_gamma_1_s * states[k, IGAMMA]])
                controls[k] = clamp_controls(u, uav)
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
                controls[k] = self.control(states[k], cen[k], vel, float(hgt[k]), inp.radius_m, pk)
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
