"""JSBSim wrapper: load our aircraft, set initial conditions, trim, step, wind and gusts.

SI units at this boundary (JSBSim works in feet/slugs inside). The JSBSim root directory is
this ``sim/`` folder: ``sim/aircraft/<name>/<name>.xml`` with the engine and propeller files
in ``sim/aircraft/<name>/Engines/``.

Controls are normalised: aileron +1 rolls right, elevator +1 is trailing edge down (nose
down), rudder +1 yaws left (JSBSim's rudder-pos-rad sign), throttle 0..1.
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jsbsim

SIM_DIR = Path(__file__).resolve().parent
DEFAULT_AIRCRAFT = "relay_uav"
FT = 0.3048
G = 9.80665
DEFAULT_DT_S = 1.0 / 120.0

_TURB_SEVERITY = {"none": 0, "light": 3, "moderate": 4, "severe": 6}


class FdmError(RuntimeError):
    """JSBSim could not load, initialise or trim the model; the message says what."""


@dataclass(frozen=True, slots=True)
class Wind:
    """Scenario wind. ``from_deg``: the direction the wind blows FROM (clockwise from north).

    ``turbulence``: "none", "light", "moderate" or "severe" (JSBSim's MIL-F-8785C Dryden
    model, ``turb-type`` 3, with ``windspeed_at_20ft`` = the steady speed, at least 3 m/s).
    A cosine gust is triggered with :meth:`Fdm.cosine_gust`.
    """

    speed_m_s: float = 0.0
    from_deg: float = 0.0
    turbulence: str = "none"

    def __post_init__(self) -> None:
        if not (math.isfinite(self.speed_m_s) and 0.0 <= self.speed_m_s <= 30.0):
            raise ValueError(f"wind speed {self.speed_m_s!r} m/s must be in 0..30")
        if not math.isfinite(self.from_deg):
            raise ValueError(f"wind direction {self.from_deg!r} is not finite")
        if self.turbulence not in _TURB_SEVERITY:
            raise ValueError(
                f"turbulence {self.turbulence!r} must be one of {', '.join(_TURB_SEVERITY)}"
            )

    @property
    def ned_m_s(self) -> tuple[float, float, float]:
        """Air-mass velocity (NED): blowing towards from_deg + 180."""
        to = math.radians(self.from_deg + 180.0)
        return self.speed_m_s * math.cos(to), self.speed_m_s * math.sin(to), 0.0

    @staticmethod
    def parse(text: str) -> Wind:
        """``"SPEED[,FROM_DEG[,TURBULENCE]]"``, e.g. ``"5,270,light"``."""
        parts = [p.strip() for p in text.split(",") if p.strip()]
        if not parts or len(parts) > 3:
            raise ValueError(f"wind {text!r}: expected SPEED[,FROM_DEG[,TURBULENCE]]")
        try:
            speed = float(parts[0])
            frm = float(parts[1]) if len(parts) > 1 else 0.0
        except ValueError as exc:
            raise ValueError(f"wind {text!r}: speed and direction must be numbers") from exc
        return Wind(speed, frm, parts[2] if len(parts) > 2 else "none")


@dataclass(frozen=True, slots=True)
class Gust:
    """A horizontal (1 - cos) gust at simulator time ``at_s``: ``speed_m_s`` from ``from_deg``
    (rises in ``rise_s``, holds ``steady_s``, decays in ``fall_s``)."""

    at_s: float
    speed_m_s: float
    from_deg: float = 0.0
    rise_s: float = 1.0
    steady_s: float = 2.0
    fall_s: float = 1.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.at_s) and self.at_s >= 0.0):
            raise ValueError(f"gust time {self.at_s!r} s must be >= 0")
        if not (math.isfinite(self.speed_m_s) and 0.0 < self.speed_m_s <= 20.0):
            raise ValueError(f"gust speed {self.speed_m_s!r} m/s must be in (0, 20]")
        for name, v in (("rise", self.rise_s), ("steady", self.steady_s), ("fall", self.fall_s)):
            if not (math.isfinite(v) and 0.0 <= v <= 60.0):
                raise ValueError(f"gust {name} time {v!r} s must be in 0..60")

    @property
    def towards_ned(self) -> tuple[float, float, float]:
        to = math.radians(self.from_deg + 180.0)
        return math.cos(to), math.sin(to), 0.0

    @staticmethod
    def parse(text: str) -> Gust:
        """``"AT_S,SPEED[,FROM_DEG]"``, e.g. ``"30,6,270"``."""
        parts = [p.strip() for p in text.split(",") if p.strip()]
        if len(parts) not in (2, 3):
            raise ValueError(f"gust {text!r}: expected AT_S,SPEED[,FROM_DEG]")
        try:
            vals = [float(p) for p in parts]
        except ValueError as exc:
            raise ValueError(f"gust {text!r}: numbers expected") from exc
        return Gust(*vals)


@dataclass(frozen=True, slots=True)
class FdmState:
    t_s: float
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    alt_agl_m: float
    v_north_m_s: float
    v_east_m_s: float
    v_down_m_s: float
    roll_rad: float
    pitch_rad: float
    yaw_rad: float  # true heading, clockwise from north
    p_rad_s: float
    q_rad_s: float
    r_rad_s: float
    airspeed_m_s: float  # true airspeed
    alpha_rad: float
    beta_rad: float
    throttle: float
    rpm: float

    @property
    def groundspeed_m_s(self) -> float:
        return math.hypot(self.v_north_m_s, self.v_east_m_s)

    @property
    def course_rad(self) -> float:
        """Course over ground, clockwise from north (radians, -pi..pi)."""
        return math.atan2(self.v_east_m_s, self.v_north_m_s)

    @property
    def climb_m_s(self) -> float:
        return -self.v_down_m_s


@dataclass(frozen=True, slots=True)
class Trim:
    airspeed_m_s: float
    elevator: float
    throttle: float
    aileron: float
    rudder: float
    alpha_rad: float
    pitch_rad: float


_TRIM_CACHE: dict[tuple[str, float], Trim] = {}

_PROPS = (
    "simulation/sim-time-sec", "position/lat-geod-deg", "position/long-gc-deg",
    "position/h-sl-ft", "position/h-agl-ft", "velocities/v-north-fps", "velocities/v-east-fps",
    "velocities/v-down-fps", "attitude/phi-rad", "attitude/theta-rad", "attitude/psi-rad",
    "velocities/p-rad_sec", "velocities/q-rad_sec", "velocities/r-rad_sec", "velocities/vt-fps",
    "aero/alpha-rad", "aero/beta-rad", "fcs/throttle-pos-norm", "propulsion/engine/propeller-rpm",
)


class Fdm:
    """One JSBSim instance. Use as a context manager (``with Fdm() as f:``)."""

    def __init__(self, aircraft: str = DEFAULT_AIRCRAFT, dt_s: float = DEFAULT_DT_S) -> None:
        if not (0.001 <= dt_s <= 0.05):
            raise FdmError(f"JSBSim step {dt_s!r} s must be in 0.001..0.05")
        if not (SIM_DIR / "aircraft" / aircraft / f"{aircraft}.xml").is_file():
            raise FdmError(f"no aircraft {aircraft!r} under {SIM_DIR / 'aircraft'}")
        self.aircraft = aircraft
        self.dt_s = dt_s
        with _quiet_stdout():  # JSBSim prints a banner on stdout from C++
            self._f = jsbsim.FGFDMExec(str(SIM_DIR), None)
        self._f.set_debug_level(0)
        self._f.set_engine_path(f"aircraft/{aircraft}/Engines")
        if not self._f.load_model(aircraft):
            raise FdmError(f"JSBSim could not load aircraft {aircraft!r}")
        self._f.set_dt(dt_s)
        self._get: Callable[..., float] = self._f.get_property_value
        self._set: Callable[..., Any] = self._f.set_property_value
        self._ground_m = 0.0
        self._wind = Wind()
        pm = self._f.get_property_manager()
        self._nodes: list[Any] = [pm.get_node(p) for p in _PROPS]
        self._ctl: list[Any] = [pm.get_node(p) for p in (
            "fcs/aileron-cmd-norm", "fcs/elevator-cmd-norm", "fcs/rudder-cmd-norm",
            "fcs/throttle-cmd-norm")]
        if any(n is None for n in (*self._nodes, *self._ctl)):
            raise FdmError(f"aircraft {aircraft!r} lacks a property this wrapper reads")

    def __enter__(self) -> Fdm:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._get = self._set = _closed  # JSBSim frees on garbage collection
        self._nodes = self._ctl = []

    # --- initial conditions ----------------------------------------------------------------
    def reset(
        self,
        lat_deg: float,
        lon_deg: float,
        alt_amsl_m: float,
        heading_deg: float,
        airspeed_m_s: float,
        ground_amsl_m: float = 0.0,
        *,
        alpha_rad: float = 0.0,
        elevator: float = 0.0,
        throttle: float = 0.0,
        roll_rad: float = 0.0,
    ) -> None:
        """Put the aircraft at a point, level, with a given true airspeed and controls."""
        for name, v in (("lat", lat_deg), ("lon", lon_deg), ("alt", alt_amsl_m),
                        ("heading", heading_deg), ("airspeed", airspeed_m_s)):
            if not math.isfinite(v):
                raise FdmError(f"initial {name} {v!r} is not finite")
        s = self._set
        self._ground_m = ground_amsl_m
        s("ic/terrain-elevation-ft", ground_amsl_m / FT)
        s("ic/lat-geod-deg", lat_deg)
        s("ic/long-gc-deg", lon_deg)
        s("ic/h-sl-ft", alt_amsl_m / FT)
        s("ic/psi-true-deg", heading_deg)
        s("ic/phi-rad", roll_rad)
        s("ic/theta-rad", alpha_rad)
        # ground velocity = air velocity along the heading + the wind (JSBSim's IC would
        # ignore a wind that it has not yet run with)
        wn, we, wd = self._wind.ned_m_s
        hdg = math.radians(heading_deg)
        s("ic/vn-fps", (airspeed_m_s * math.cos(hdg) + wn) / FT)
        s("ic/ve-fps", (airspeed_m_s * math.sin(hdg) + we) / FT)
        s("ic/vd-fps", wd / FT)
        s("ic/p-rad_sec", 0.0)
        s("ic/q-rad_sec", 0.0)
        s("ic/r-rad_sec", 0.0)
        self.set_controls(0.0, elevator, 0.0, throttle)
        s("propulsion/set-running", -1)
        self.set_wind(self._wind)  # so that the initial ground velocity includes the wind
        if not self._f.run_ic():
            raise FdmError("JSBSim rejected the initial conditions")
        s("position/terrain-elevation-asl-ft", ground_amsl_m / FT)
        self.set_wind(self._wind)  # run_ic clears the wind

    def set_seed(self, seed: int) -> None:
        """Seed JSBSim's random generator (turbulence), for repeatable runs."""
        self._set("simulation/randomseed", int(seed))

    # --- wind --------------------------------------------------------------------------------
    def set_wind(self, wind: Wind) -> None:
        self._wind = wind
        n, e, d = wind.ned_m_s
        s = self._set
        s("atmosphere/wind-north-fps", n / FT)
        s("atmosphere/wind-east-fps", e / FT)
        s("atmosphere/wind-down-fps", d / FT)
        sev = _TURB_SEVERITY[wind.turbulence]
        if sev:
            s("atmosphere/turb-type", 3)
            s("atmosphere/turbulence/milspec/windspeed_at_20ft_AGL-fps", max(wind.speed_m_s, 3.0) / FT)
            s("atmosphere/turbulence/milspec/severity", sev)
        else:
            s("atmosphere/turb-type", 0)

    def gust(self, g: Gust) -> None:
        """Start a scenario gust now."""
        self.cosine_gust(g.speed_m_s, g.towards_ned, g.rise_s, g.steady_s, g.fall_s)

    def cosine_gust(self, magnitude_m_s: float, direction_ned: tuple[float, float, float],
                    rise_s: float = 1.0, steady_s: float = 2.0, fall_s: float = 1.0) -> None:
        """A (1 - cos) gust in the local NED frame, starting now; ``direction_ned`` is where
        the air moves to."""
        if not (math.isfinite(magnitude_m_s) and abs(magnitude_m_s) <= 30.0):
            raise FdmError(f"gust magnitude {magnitude_m_s!r} m/s must be within +-30")
        s = self._set
        s("atmosphere/cosine-gust/startup-duration-sec", rise_s)
        s("atmosphere/cosine-gust/steady-duration-sec", steady_s)
        s("atmosphere/cosine-gust/end-duration-sec", fall_s)
        s("atmosphere/cosine-gust/magnitude-ft_sec", magnitude_m_s / FT)
        s("atmosphere/cosine-gust/frame", 3)  # 3 = local NED
        s("atmosphere/cosine-gust/X-velocity-ft_sec", direction_ned[0])
        s("atmosphere/cosine-gust/Y-velocity-ft_sec", direction_ned[1])
        s("atmosphere/cosine-gust/Z-velocity-ft_sec", direction_ned[2])
        s("atmosphere/cosine-gust/start", 1)

    # --- stepping ------------------------------------------------------------------------------
    def set_controls(self, aileron: float, elevator: float, rudder: float, throttle: float) -> None:
        a, e, r, t = self._ctl
        a.set_double_value(_clip(aileron, -1.0, 1.0))
        e.set_double_value(_clip(elevator, -1.0, 1.0))
        r.set_double_value(_clip(rudder, -1.0, 1.0))
        t.set_double_value(_clip(throttle, 0.0, 1.0))

    def step(self, n: int = 1) -> None:
        run = self._f.run
        for _ in range(n):
            if not run():
                raise FdmError("JSBSim stopped")

    def state(self) -> FdmState:
        v = [n.get_double_value() for n in self._nodes]
        if not math.isfinite(sum(v)):
            raise FdmError("JSBSim state is not finite (the model diverged)")
        return FdmState(
            t_s=v[0], lat_deg=v[1], lon_deg=v[2], alt_amsl_m=v[3] * FT, alt_agl_m=v[4] * FT,
            v_north_m_s=v[5] * FT, v_east_m_s=v[6] * FT, v_down_m_s=v[7] * FT,
            roll_rad=v[8], pitch_rad=v[9], yaw_rad=_wrap(v[10]),
            p_rad_s=v[11], q_rad_s=v[12], r_rad_s=v[13], airspeed_m_s=v[14] * FT,
            alpha_rad=v[15], beta_rad=v[16], throttle=v[17], rpm=v[18],
        )

    def prop(self, name: str) -> float:
        """Raw JSBSim property (for tests and diagnostics)."""
        return float(self._get(name))

    # --- trim ----------------------------------------------------------------------------------
    def start_trimmed(self, lat_deg: float, lon_deg: float, alt_amsl_m: float,
                      heading_deg: float, airspeed_m_s: float,
                      ground_amsl_m: float = 0.0) -> Trim:
        """Start in level trimmed flight exactly at a point and heading (air start).

        The trim (wind-free, cached per airspeed and aircraft) is flown somewhere, then the
        aircraft is re-initialised here with the trimmed angle of attack and controls; the
        propeller spins up within about 0.5 s (JSBSim's run_ic stops it).
        """
        key = (self.aircraft, round(airspeed_m_s, 3))
        tr = _TRIM_CACHE.get(key)
        if tr is None:
            # trimmed in a scratch instance, so that this one's history (and so the run) is
            # the same whether or not the trim was cached
            with Fdm(self.aircraft, self.dt_s) as scratch:
                tr = scratch.trim(airspeed_m_s, alt_amsl_m=alt_amsl_m)
            _TRIM_CACHE[key] = tr
        self.reset(lat_deg, lon_deg, alt_amsl_m, heading_deg, airspeed_m_s,
                   ground_amsl_m=ground_amsl_m, alpha_rad=tr.alpha_rad, elevator=tr.elevator,
                   throttle=tr.throttle)
        self.set_controls(tr.aileron, tr.elevator, tr.rudder, tr.throttle)
        return tr

    def trim_level(self, airspeed_m_s: float, alt_amsl_m: float = 200.0,
                   lat_deg: float = 51.9, lon_deg: float = 4.45, heading_deg: float = 0.0) -> Trim:
        """Wings-level, constant-altitude trim at a true airspeed (see :meth:`trim`)."""
        return self.trim(airspeed_m_s, alt_amsl_m=alt_amsl_m, lat_deg=lat_deg, lon_deg=lon_deg,
                         heading_deg=heading_deg)

    def trim(self, airspeed_m_s: float, *, bank_rad: float = 0.0, throttle: float | None = None,
             alt_amsl_m: float = 200.0, lat_deg: float = 51.9, lon_deg: float = 4.45,
             heading_deg: float = 0.0, settle_s: float = 80.0) -> Trim:
        """Steady flight at a true airspeed and bank: level (``throttle=None``: throttle is
        trimmed) or at a fixed throttle (the elevator holds the airspeed; it climbs or sinks).

        JSBSim's own trim does not converge with the brushless-motor propeller model (it
        reports "udot doesn't appear to be trimmable"), so this settles the aircraft with
        slow integral loops on elevator, throttle, aileron (bank) and rudder (sideslip),
        averages the last 3 s and leaves the aircraft in that settled state with the controls
        FROZEN at the averages: what follows is open-loop flight.
        """
        if not (5.0 <= airspeed_m_s <= 40.0):
            raise FdmError(f"trim airspeed {airspeed_m_s!r} m/s outside 5..40")
        if not (abs(bank_rad) <= math.radians(70.0)):
            raise FdmError(f"trim bank {bank_rad!r} rad outside +-70 deg")
        if throttle is not None and not (0.0 <= throttle <= 1.0):
            raise FdmError(f"trim throttle {throttle!r} outside 0..1")
        elev, thr, ail, rud = -0.1, 0.3 if throttle is None else throttle, 0.0, 0.0
        pitch_t = 0.0
        self.reset(lat_deg, lon_deg, alt_amsl_m, heading_deg, airspeed_m_s, elevator=elev,
                   throttle=thr, roll_rad=bank_rad)
        dt = self.dt_s
        n = int(round(settle_s / dt))
        avg = int(round(3.0 / dt))
        acc = [0.0] * 7
        for i in range(n):
            st = self.state()
            gamma = math.asin(_clip(st.climb_m_s / max(st.airspeed_m_s, 1.0), -1.0, 1.0))
            dv = st.airspeed_m_s - airspeed_m_s
            if throttle is None:
                # elevator (nose-up is negative) holds gamma = 0, throttle holds the airspeed
                elev += dt * (1.5 * gamma + 0.3 * (st.alt_amsl_m - alt_amsl_m) / 20.0)
                elev_cmd = elev + 0.3 * st.q_rad_s + 0.8 * gamma
                thr = _clip(thr - dt * 0.08 * dv, 0.0, 1.0)
            else:
                # a pitch target holds the airspeed (too fast -> nose up), elevator the pitch
                pitch_t = _clip(pitch_t + dt * 0.04 * dv, -0.5, 0.7)
                elev += dt * 0.5 * (st.pitch_rad - pitch_t)
                elev_cmd = elev + 1.5 * (st.pitch_rad - pitch_t) + 0.3 * st.q_rad_s
            e_bank = bank_rad - st.roll_rad
            ail += dt * 2.0 * e_bank
            ail_cmd = ail + 2.0 * e_bank - 0.1 * st.p_rad_s
            rud -= dt * 2.0 * st.beta_rad
            rud_cmd = rud - 1.0 * st.beta_rad
            self.set_controls(ail_cmd, elev_cmd, rud_cmd, thr)
            self.step()
            if i >= n - avg:
                for k, x in enumerate((elev_cmd, thr, ail_cmd, rud_cmd, st.alpha_rad,
                                       st.pitch_rad, 1.0)):
                    acc[k] += x
        elev, thr, ail, rud, alpha, pitch = (a / acc[6] for a in acc[:6])
        st = self.state()
        bad_climb = throttle is None and abs(st.climb_m_s) > 0.5
        if abs(st.airspeed_m_s - airspeed_m_s) > 1.0 or bad_climb or \
                abs(st.roll_rad - bank_rad) > math.radians(3.0):
            raise FdmError(f"trim at {airspeed_m_s} m/s, bank {math.degrees(bank_rad):.0f} deg "
                           f"did not settle (airspeed {st.airspeed_m_s:.1f} m/s, climb "
                           f"{st.climb_m_s:.2f} m/s, bank {math.degrees(st.roll_rad):.1f} deg)")
        self.set_controls(ail, elev, rud, thr)
        return Trim(airspeed_m_s, elev, thr, ail, rud, alpha, pitch)


@contextlib.contextmanager
def _quiet_stdout() -> Iterator[None]:
    try:
        sys.stdout.flush()
        fd = os.dup(1)
    except (OSError, ValueError, AttributeError):
        yield
        return
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), 1)
            try:
                yield
            finally:
                os.dup2(fd, 1)
    finally:
        os.close(fd)


def _closed(*_a: object) -> float:
    raise FdmError("the JSBSim instance is closed")


def _clip(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi
