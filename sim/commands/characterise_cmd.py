"""``relay-sim characterise``: step responses of the emulated ArduPlane (JSBSim + inner loops)
driven through its GUIDED interface, as the companion drives it: airspeed by
GUIDED_CHANGE_SPEED, turn rate by a roll override (bank = atan(v w / g), SET_ATTITUDE_TARGET
type_mask 198), climb by GUIDED_CHANGE_ALTITUDE. Prints the achieved time constants and
writes them as JSON so the NMPC model (``[uav] tau_v_s``, ``tau_wchi_s``, ``tau_wgamma_s``)
can be set from them. ``--personality px4`` measures the PX4 path instead: the emulated PX4 in
OFFBOARD driven by the companion's own PX4 adapter (:mod:`sim.characterise_px4`).
``--params-out FILE`` writes the parameter file (``--params`` or the default) with the three
``[uav] tau_*`` values replaced by the suggested ones, for ``relay-sim mission --params FILE``.

The time constant of a step is the time to 63.2 % of the way from the initial to the
settled value (so it includes any pure delay); 10 %/90 % times, settled value, gain
(settled / commanded) and overshoot are reported too.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav

from companion.params import default_params_path, load_params
from sim.autopilot.ardupilot import GUIDED
from sim.autopilot.core import Vehicle, VehicleConfig
from sim.fdm import FdmState, G, Wind

DT_S = 1.0 / 60.0


@dataclass(frozen=True, slots=True)
class Step:
    name: str
    unit: str
    commanded: float
    initial: float
    settled: float
    gain: float
    t10_s: float
    tau_s: float  # t63
    t90_s: float
    overshoot_pct: float


def fit_step(name: str, unit: str, t: list[float], y: list[float], commanded: float,
             settle_window_s: float = 2.0) -> Step:
    """First-order figures of a recorded step response (t from the command, y the signal)."""
    if len(t) < 10 or len(t) != len(y):
        raise ValueError(f"{name}: too few samples for a step response")
    y0 = sum(y[:3]) / 3.0
    tail = [v for tt, v in zip(t, y) if tt >= t[-1] - settle_window_s]
    yss = sum(tail) / len(tail)
    span = yss - y0
    nan = float("nan")
    if abs(span) < 1e-9:
        return Step(name, unit, commanded, y0, yss, nan, nan, nan, nan, nan)

    def crossing(frac: float) -> float:
        level = y0 + frac * span
        for k in range(1, len(t)):
            a, b = y[k - 1] - level, y[k] - level
            if (a < 0 <= b) if span > 0 else (a > 0 >= b):
                return t[k - 1] + (t[k] - t[k - 1]) * (a / (a - b) if a != b else 0.0)
        return nan

    peak = max(y) if span > 0 else min(y)
    over = max(0.0, (peak - yss) / span * 100.0) if span else 0.0
    gain = (yss - y0) / (commanded - y0) if abs(commanded - y0) > 1e-9 else nan
    return Step(name, unit, commanded, y0, yss, gain, crossing(0.1), crossing(0.632),
                crossing(0.9), over)


class _Rig:
    """One emulated ArduPlane flying in GUIDED, driven by MAVLink messages in-process."""

    def __init__(self, airspeed_m_s: float, alt_m: float, wind: Wind) -> None:
        cfg = VehicleConfig(udp_port=-1, tcp_port=-1, start="air", boot_delay_s=0.0,
                            start_airspeed_m_s=airspeed_m_s, start_alt_m=alt_m, wind=wind)
        from sim.world import make_personality

        self.v = Vehicle(cfg, make_personality("ardupilot"))
        self.enc = mav.MAVLink(None, srcSystem=255, srcComponent=191)
        self.t = 0.0
        self._prev: FdmState | None = None
        self.course_rate = 0.0

    def step(self, n: int = 1) -> None:
        for _ in range(n):
            self.t += DT_S
            self.v.step(self.t, DT_S)
            st = self.v.state()
            if self._prev is not None:
                d = math.remainder(st.course_rad - self._prev.course_rad, 2 * math.pi)
                self.course_rate += (d / DT_S - self.course_rate) * min(1.0, DT_S / 0.05)
            self._prev = st
            self.v.outbox.clear()

    def send(self, msg: Any) -> None:
        self.v.p.handle(self.v, msg)
        self.v.outbox.clear()

    def command_int(self, cmd: int, p1: float = 0, p2: float = 0, p3: float = 0,
                    z: float = 0.0) -> None:
        self.send(self.enc.command_int_encode(self.v.cfg.system_id, 1,
                                              mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, cmd, 0, 0,
                                              p1, p2, p3, 0, 0, 0, z))

    def roll(self, roll_rad: float) -> None:
        r = roll_rad / 2.0
        q = [math.cos(r), math.sin(r), 0.0, 0.0]
        self.send(self.enc.set_attitude_target_encode(0, self.v.cfg.system_id, 1, 198, q,
                                                      0, 0, 0, 0))

    def record(self, seconds: float, signal: Callable[[], float],
               each_tick: Callable[[], None] | None = None) -> tuple[list[float], list[float]]:
        t0 = self.t
        ts, ys = [], []
        for _ in range(int(round(seconds / DT_S))):
            if each_tick is not None:
                each_tick()
            self.step()
            ts.append(self.t - t0)
            ys.append(signal())
        return ts, ys

    def settle_guided(self, seconds: float = 8.0) -> None:
        """Wings level on the current course, at the current height, then let it settle."""
        if self.v.mode != GUIDED:
            self.v.set_mode(GUIDED)
        st = self.v.state()
        self.command_int(mav.MAV_CMD_GUIDED_CHANGE_HEADING, 0,
                         math.degrees(st.course_rad) % 360.0, 5.0)
        self.step(int(seconds / DT_S))


def check_inputs(airspeed_m_s: float, speed_step_m_s: float, turn_rate_rad_s: float,
                 climb_step_m: float) -> None:
    """The step sizes every personality's characterisation accepts (ValueError otherwise)."""
    if not (12.0 <= airspeed_m_s <= 28.0):
        raise ValueError(f"airspeed {airspeed_m_s!r} m/s must be in 12..28")
    if not (0.5 <= abs(speed_step_m_s) <= 8.0):
        raise ValueError(f"speed step {speed_step_m_s!r} m/s must be 0.5..8 in size")
    if not (0.02 <= abs(turn_rate_rad_s) <= 1.0):
        raise ValueError(f"turn rate {turn_rate_rad_s!r} rad/s must be 0.02..1 in size")
    if not (10.0 <= climb_step_m <= 200.0):
        raise ValueError(f"climb step {climb_step_m!r} m must be in 10..200")


def characterise(airspeed_m_s: float = 20.0, speed_step_m_s: float = 4.0,
                 turn_rate_rad_s: float = 0.3, climb_step_m: float = 60.0, alt_m: float = 120.0,
                 wind: Wind | None = None) -> dict[str, Any]:
    check_inputs(airspeed_m_s, speed_step_m_s, turn_rate_rad_s, climb_step_m)
    rig = _Rig(airspeed_m_s, alt_m, wind or Wind())
    v = rig.v
    rig.command_int(mav.MAV_CMD_GUIDED_CHANGE_SPEED, 0, airspeed_m_s, 0)
    rig.settle_guided(10.0)
    steps: dict[str, Step] = {}

    # speed
    target = airspeed_m_s + speed_step_m_s
    rig.command_int(mav.MAV_CMD_GUIDED_CHANGE_SPEED, 0, target, 0)
    ts, ys = rig.record(14.0, lambda: v.state().airspeed_m_s)
    steps["speed"] = fit_step("speed", "m/s", ts, ys, target)
    rig.command_int(mav.MAV_CMD_GUIDED_CHANGE_SPEED, 0, airspeed_m_s, 0)
    rig.settle_guided(12.0)

    # turn rate via a roll override (re-sent at 10 Hz, as a companion would)
    bank = math.atan(airspeed_m_s * turn_rate_rad_s / G)
    limit = v.loops.limits.roll_max_rad
    bank_cmd = max(-limit, min(limit, bank))
    tick = [0]

    def resend() -> None:
        if tick[0] % 6 == 0:
            rig.roll(bank_cmd)
        tick[0] += 1

    ts, ys = rig.record(6.0, lambda: rig.course_rate, resend)
    steps["turn_rate"] = fit_step("turn_rate", "rad/s", ts, ys, turn_rate_rad_s)
    rig.settle_guided(3.5)  # the override lapses (GUIDED_TIMEOUT) and the heading is held
    rig.settle_guided(8.0)
    # roll itself (inner loop)
    tick[0] = 0
    ts, ys = rig.record(4.0, lambda: v.state().roll_rad, resend)
    steps["roll"] = fit_step("roll", "rad", ts, ys, bank_cmd)
    rig.settle_guided(3.5)
    rig.settle_guided(8.0)

    # climb rate (CHANGE_ALTITUDE, param3 = 0: as fast as TECS allows)
    h_rel = v.state().alt_amsl_m - v.home_alt_amsl_m
    climb_max = v.loops.limits.climb_max_m_s
    rig.command_int(mav.MAV_CMD_GUIDED_CHANGE_ALTITUDE, 0, 0, 0, h_rel + climb_step_m)
    window = min(climb_step_m / climb_max * 0.8, 12.0)
    ts, ys = rig.record(window, lambda: v.state().climb_m_s)
    steps["climb"] = fit_step("climb", "m/s", ts, ys, climb_max)

    return report("ardupilot", steps, {
        "airspeed_m_s": airspeed_m_s, "speed_step_m_s": speed_step_m_s,
        "turn_rate_rad_s": turn_rate_rad_s, "bank_cmd_deg": math.degrees(bank_cmd),
        "bank_limited": abs(bank_cmd) < abs(bank) - 1e-9,
        "climb_step_m": climb_step_m, "alt_m": alt_m,
        "wind": asdict(wind or Wind()), "aircraft": v.fdm.aircraft,
        "personality": "ardupilot GUIDED"})


def report(personality: str, steps: dict[str, Step], conditions: dict[str, Any]) -> dict[str, Any]:
    """The characterisation result both personalities write: conditions, every step's
    figures, and the NMPC time constants they suggest (each step's t63)."""
    tau = {k: s.tau_s for k, s in steps.items()}
    return {
        "personality": personality,
        "conditions": conditions,
        "steps": {k: asdict(s) for k, s in steps.items()},
        "suggested_params": {"tau_v_s": tau["speed"], "tau_wchi_s": tau["turn_rate"],
                             "tau_wgamma_s": tau["climb"]},
        "paper_assumes_s": 1.0 / 3.0,
    }


TAU_KEYS = ("tau_v_s", "tau_wchi_s", "tau_wgamma_s")
_SECTION = re.compile(r"^\s*\[\[?\s*([A-Za-z0-9_.\"-]+)\s*\]\]?\s*(#.*)?$")
_TAU_LINE = re.compile(r"^(\s*(tau_v_s|tau_wchi_s|tau_wgamma_s)\s*=\s*)([^#\s][^#]*?)(\s*)(#.*)?$")


def params_with_taus(text: str, taus: dict[str, float], note: str = "") -> str:
    """A parameter file's text with only the ``[uav] tau_*`` values replaced (comments and
    layout kept; ``note`` becomes a comment line at the top). ValueError for a value that is
    not a usable time constant (not finite, or not > 0 as ``companion.params`` demands) or a
    file whose ``[uav]`` section does not hold each of the three keys once, on its own line."""
    for key in TAU_KEYS:
        val = taus.get(key)
        if val is None or not math.isfinite(val) or not val > 0 or round(val, 3) <= 0:
            raise ValueError(f"suggested [uav] {key} = {val!r} s is not a usable time constant "
                             "(params want a finite value > 0): no parameter file written")
    lines = text.splitlines(keepends=True)
    section = ""
    found: dict[str, int] = {}
    for i, line in enumerate(lines):
        body = line.rstrip("\r\n")
        m = _SECTION.match(body)
        if m:
            section = m.group(1)
            continue
        m = _TAU_LINE.match(body)
        if section != "uav" or m is None:
            continue
        key, old = m.group(2), m.group(3)
        if key in found:
            raise ValueError(f"[uav] {key} is set twice in the parameter file")
        found[key] = i
        new = f"{taus[key]:.3f}"
        # the comment stays in its column (at least one space after a longer value)
        pad = " " * max(1, len(m.group(4)) + len(old) - len(new)) if m.group(5) else ""
        lines[i] = m.group(1) + new + pad + (m.group(5) or "") + line[len(body):]
    missing = [k for k in TAU_KEYS if k not in found]
    if missing:
        raise ValueError(f"the parameter file's [uav] section has no line of its own for "
                         f"{', '.join(missing)}: cannot write its time constants")
    head = f"# {note}\n" if note else ""
    return head + "".join(lines)


def write_params_out(src: Path, out: Path, taus: dict[str, float], note: str = "") -> None:
    """Write ``src`` with the suggested time constants to ``out``, after checking that the
    result loads (``companion.params.load_params``) and carries them."""
    text = params_with_taus(src.read_text(encoding="utf-8"), taus, note)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    try:
        uav = load_params(tmp).uav
        got = {k: getattr(uav, k) for k in TAU_KEYS}
        if any(abs(got[k] - round(taus[k], 3)) > 1e-9 for k in TAU_KEYS):
            raise ValueError(f"the written parameter file carries {got}, not {taus}")
    except ValueError:
        tmp.unlink()
        raise
    tmp.replace(out)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--personality", choices=("ardupilot", "px4"), default="ardupilot",
                   help="ardupilot: the emulated ArduPlane through GUIDED (default); px4: the "
                        "emulated PX4 in OFFBOARD driven by the companion's PX4 adapter")
    p.add_argument("--airspeed", type=float, default=20.0, help="trim airspeed, m/s (12..28)")
    p.add_argument("--speed-step", type=float, default=4.0, help="speed step, m/s")
    p.add_argument("--turn-rate", type=float, default=0.3, help="turn-rate step, rad/s")
    p.add_argument("--climb-step", type=float, default=60.0, help="altitude step, m")
    p.add_argument("--wind", default="0", help="SPEED[,FROM_DEG[,TURBULENCE]] (default calm)")
    p.add_argument("--px4-stream-hz", type=float, default=10.0,
                   help="px4: the adapter's setpoint rate, Hz (as relay-companion run's)")
    p.add_argument("--params", default=None,
                   help="parameter file (default params/default.toml): the px4 adapter's "
                        "envelope and tick, and the base of --params-out")
    p.add_argument("--params-out", default=None,
                   help="also write the --params file with [uav] tau_v_s, tau_wchi_s, "
                        "tau_wgamma_s set to the suggested values")
    p.add_argument("--out", default="bench-results/characterise.json", help="JSON output file")


def run(args: argparse.Namespace) -> int:
    try:
        src = Path(args.params) if args.params else default_params_path()
        params = load_params(src)
        if args.params_out:  # a file that cannot take the values fails before the run
            params_with_taus(src.read_text(encoding="utf-8"), dict.fromkeys(TAU_KEYS, 1.0))
        wind = Wind.parse(args.wind)
        if args.personality == "px4":
            from sim.characterise_px4 import characterise_px4

            res = characterise_px4(params, args.airspeed, args.speed_step, args.turn_rate,
                                   args.climb_step, wind=wind, stream_hz=args.px4_stream_hz)
        else:
            res = characterise(args.airspeed, args.speed_step, args.turn_rate, args.climb_step,
                               wind=wind)
    except (ValueError, OSError, RuntimeError) as exc:
        print(f"relay-sim characterise: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2))
    c = res["conditions"]
    print(f"step responses at {c['airspeed_m_s']:g} m/s ({c['aircraft']}, {c['personality']})")
    print(f"{'step':10s} {'command':>10s} {'settled':>10s} {'gain':>6s} {'t10':>6s} "
          f"{'tau(t63)':>9s} {'t90':>6s} {'overshoot':>9s}")
    for s in res["steps"].values():
        print(f"{s['name']:10s} {s['commanded']:10.3f} {s['settled']:10.3f} {s['gain']:6.2f} "
              f"{s['t10_s']:6.2f} {s['tau_s']:9.2f} {s['t90_s']:6.2f} "
              f"{s['overshoot_pct']:8.0f}%")
    if c["bank_limited"]:
        limit = "ROLL_LIMIT_DEG" if args.personality == "ardupilot" else "envelope.bank_max_deg"
        print(f"note: the turn-rate command needs more bank than {limit}; flown at "
              f"{c['bank_cmd_deg']:.1f} deg")
    sp = res["suggested_params"]
    print(f"suggested [uav] tau_v_s = {sp['tau_v_s']:.2f}, tau_wchi_s = {sp['tau_wchi_s']:.2f}, "
          f"tau_wgamma_s = {sp['tau_wgamma_s']:.2f} (the paper assumes 0.33)")
    print(f"wrote {out}")
    if args.params_out:
        note = (f"[uav] tau_* from relay-sim characterise --personality {args.personality} "
                f"at {c['airspeed_m_s']:g} m/s (was {src.name})")
        try:
            write_params_out(src, Path(args.params_out), sp, note)
        except (ValueError, OSError) as exc:
            print(f"relay-sim characterise: {exc}", file=sys.stderr)
            return 2
        print(f"wrote {args.params_out} (relay-sim mission all --params {args.params_out})")
    return 0
