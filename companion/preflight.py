"""Preflight checks for the companion board (``relay-companion preflight``).

Each check returns a :class:`Check` with a plain verdict (PASS / WARN / FAIL / SKIP) and the
reason in words; the board is fit to fly only if every check passes (WARN: passes, with something
the operator should know; each PX4 parameter gets its own verdict line). In order:

1. params     the parameter file is valid;
2. table      the orbit table loads (checksums, version) and matches the params and map hashes;
3. no-fly     the no-fly zone file, if one is given, is valid (``companion.no_fly``);
4. solver     the NMPC builds (one slot per no-fly zone, as the service builds it) and solves a
              sample problem (an orbit from the table) within the tick budget on this CPU; the
              measured margin is reported;
5. autopilot  the autopilot answers with the expected kind, fixed-wing, a supported firmware and
              the parameters the adapter relies on, in sane ranges (PARAM_REQUEST_READ); with a
              signing key (``signing_key``, same file rules as ``relay-companion run``) the probe
              signs what it sends and checks what it hears, and a missing, wrong or unused key
              is said in so many words;
6. zenoh      the Zenoh router/peers are reachable.
"""

from __future__ import annotations

import math
import statistics
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from companion.clock import MonotonicClock
from companion.datatypes import OrbitLookup, VehicleState
from companion.frames import G_M_S2, bank_to_turn_rate
from companion.params import Params, ParamsError, load_params

PASS, WARN, FAIL, SKIP = "PASS", "WARN", "FAIL", "SKIP"


@dataclass(frozen=True, slots=True)
class Check:
    name: str
    verdict: str
    detail: str
    problems: tuple[str, ...] = ()
    data: dict[str, Any] = field(default_factory=dict)
    items: tuple[tuple[str, str], ...] = ()  # (verdict, line): one per sub-check (PX4 parameters)

    @property
    def ok(self) -> bool:
        """Fit to fly: passed, or passed with warnings (WARN never grounds the board)."""
        return self.verdict in (PASS, WARN)


def _fail(name: str, detail: str, *problems: str, **data: Any) -> Check:
    return Check(name, FAIL, detail, tuple(problems), dict(data))


# --- 1. params -------------------------------------------------------------------------------
def check_params(path: str | Path) -> tuple[Check, Params | None]:
    try:
        p = load_params(path)
    except ParamsError as exc:
        return _fail("params", str(exc)), None
    return Check("params", PASS, f"{path} valid (mission {p.mission.name!r}, hash "
                 f"{p.hash()[:12]})", data={"hash": p.hash()}), p


# --- 2. table --------------------------------------------------------------------------------
def check_table(path: str | Path, params: Params | None, map_hash: str | None) -> tuple[Check, Any]:
    from companion.orbit_table import OrbitTable, TableError, table_params_hash

    if params is None:
        return Check("table", SKIP, "needs valid params (the table must match their hash)"), None
    try:
        table = OrbitTable.load(path, map_hash or None, table_params_hash(params))
    except TableError as exc:
        return _fail("table", str(exc)), None
    x0, y0, x1, y1 = table.bounds_m
    detail = (f"{path} ok: map {table.map_hash[:12]}" + (" (as expected)" if map_hash else
              " (map hash NOT checked: set --map-hash / RELAY_MAP_HASH)")
              + f", params {table.params_hash[:12]}, {x1 - x0:.0f} x {y1 - y0:.0f} m")
    if not map_hash:
        table.close()
        return _fail("table", detail, "no expected map hash given: cannot tell the table is for "
                     "this mission's map"), None
    return Check("table", PASS, detail, data={"map_hash": table.map_hash}), table


# --- 3. solver -------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class SampleProblem:
    """A convoy driving east and west (``speed_m_s`` at most, ``amplitude_m`` either side) about
    a valid table cell, so a run of any length stays on the table; the UAV starts off its orbit."""

    state: VehicleState
    convoy_xy_m: np.ndarray  # (2,) at t = 0
    speed_m_s: float
    amplitude_m: float

    def convoy_at(self, t_s: np.ndarray) -> np.ndarray:
        """Convoy positions (len(t), 2) at mission times ``t_s``."""
        t = np.asarray(t_s, dtype=float)
        dx = self.amplitude_m * np.sin(self.speed_m_s * t / self.amplitude_m)
        return self.convoy_xy_m + np.column_stack([dx, np.zeros_like(dx)])


def sample_problem(params: Params, table: Any | None) -> tuple[SampleProblem, Callable[[np.ndarray], OrbitLookup]]:
    """A sample problem and its orbit source (the table, or a fixed orbit without one)."""
    r = params.orbit.r_d_m
    if table is not None:
        x0, y0, x1, y1 = table.bounds_m
        gx, gy = np.meshgrid(np.linspace(x0, x1, 41)[1:-1], np.linspace(y0, y1, 41)[1:-1])
        cand = np.column_stack([gx.ravel(), gy.ravel()])
        look = table.lookup(cand)
        ok = np.flatnonzero(look.valid)
        if ok.size:
            mid = np.array([(x0 + x1) / 2, (y0 + y1) / 2])
            k = ok[np.argmin(np.linalg.norm(cand[ok] - mid, axis=1))]
            convoy = cand[k]
            lookup: Callable[[np.ndarray], OrbitLookup] = table.lookup
            c, h = look.centre_xy_m[k], float(look.height_m[k])
        else:
            table = None
    if table is None:
        convoy = np.zeros(2)
        h = max(params.orbit.h_min_m, 60.0)
        c = convoy.copy()

        def lookup(xy: np.ndarray) -> OrbitLookup:
            n = len(xy)
            return OrbitLookup(np.asarray(xy, dtype=float).copy(), np.full(n, h), np.zeros(n),
                               np.ones(n, dtype=bool))

    # Start well off the orbit, 20 m low and flying away from it, so the solver has work.
    state = VehicleState(stamp_s=0.0, x_m=float(c[0]) + 3 * r, y_m=float(c[1]), z_m=h - 20.0,
                         chi_rad=0.0, gamma_rad=0.0, airspeed_m_s=params.uav.v0_m_s)
    amp = 100.0 if table is None else max(5.0, min(100.0, (x1 - x0) / 4, (y1 - y0) / 4))
    return SampleProblem(state, np.asarray(convoy, dtype=float), 2.0, amp), lookup


def mirrored_pair(plan: Any, centres_xy_m: np.ndarray) -> Any:
    """The pair UAV as the paper's symmetric partner: our last plan reflected through the
    orbit centre of each stage (exactly the desired separation of pi), as its published plan."""
    from companion.guidance import PairPlan

    xyz = np.array(plan.positions(), dtype=float)
    xyz[:, :2] = 2.0 * np.asarray(centres_xy_m, dtype=float) - xyz[:, :2]
    if not np.all(np.isfinite(xyz)):
        return None  # a stage without an orbit: no pair plan this tick (as if it were stale)
    return PairPlan(stamp_s=plan.stamp_s, ts_s=plan.ts_s, xyz_m=xyz)


def check_no_fly(path: str | Path | None, table: Any | None) -> tuple[Check, Any]:
    """The zone file given to ``relay-companion run --no-fly`` (its centres in the table's
    map frame) -> (check, NoFlyZones or None)."""
    from companion.frames import origin_of_table_meta
    from companion.no_fly import NoFlyError, NoFlyZones, load_no_fly

    if not path:
        return Check("no-fly", PASS, "no zone file given (--no-fly, $RELAY_NO_FLY): only the "
                     "autopilot's geofence keeps the UAV out of anywhere"), NoFlyZones("", (), ())
    if table is None:
        return Check("no-fly", SKIP, "needs a valid table (the map origin)"), None
    try:
        origin = origin_of_table_meta(table.header.get("meta", {}))
    except ValueError as exc:
        return _fail("no-fly", f"{table.path}: {exc}"), None
    try:
        zones = load_no_fly(path, origin)
    except NoFlyError as exc:
        return _fail("no-fly", str(exc)), None
    return Check("no-fly", PASS, f"{len(zones.zones)} zone(s) from {path}: {zones.describe()}",
                 data={"zones": len(zones.zones)}), zones


def check_solver(params: Params | None, table: Any | None, ticks: int = 20,
                 timer: Callable[[], float] = time.perf_counter,
                 no_fly: tuple[Any, ...] = (), slots: int | None = None) -> Check:
    """Build the NMPC as the service does (one slot per zone, or ``slots``: MAX_ZONES with
    --gcs-no-fly) and run ``ticks`` closed-loop ticks on a sample, with the zones."""
    if params is None:
        return Check("solver", SKIP, "needs valid params")
    from companion.guidance import GuidanceInput, GuidanceStatus
    from companion.model import vehicle_state
    from companion.nmpc import Nmpc

    t0 = timer()
    try:
        n_slots = len(no_fly) if slots is None else max(slots, len(no_fly))
        nmpc = Nmpc(params, max_no_fly=n_slots)  # as relay-companion run builds it
    except Exception as exc:  # a solver that cannot be built is a clear FAIL, not a crash
        return _fail("solver", f"the NMPC could not be built: {type(exc).__name__}: {exc}")
    build_s = timer() - t0
    prob, lookup = sample_problem(params, table)
    ts, n = nmpc.ts_s, nmpc.horizon
    state = prob.state
    pair = None
    tick_s_list: list[float] = []
    statuses: dict[str, int] = {}
    for k in range(ticks):
        t = k * ts
        t_start = timer()
        stages = t + ts * np.arange(n + 1)
        xy = prob.convoy_at(stages)
        orbits = lookup(xy)
        try:
            out = nmpc.step(GuidanceInput(state=state, orbits=orbits,
                                          radius_m=params.orbit.r_d_m, pair=pair, no_fly=no_fly))
        except Exception as exc:  # the service's loop would have to survive this: report it
            return _fail("solver", f"{nmpc.solver_name} ({nmpc.backend}) built in {build_s:.1f} s, "
                         f"but tick {k + 1} of the sample problem raised", f"{type(exc).__name__}: "
                         f"{str(exc).strip().splitlines()[-1][-200:]}", build_s=build_s)
        tick_s_list.append(timer() - t_start)
        statuses[out.status.value] = statuses.get(out.status.value, 0) + 1
        if not np.all(np.isfinite(out.plan.states)):
            return _fail("solver", f"tick {k + 1} of the sample problem returned a non-finite plan "
                         f"({out.status.value}: {out.detail})", build_s=build_s)
        pair = mirrored_pair(out.plan, orbits.centre_xy_m)
        state = vehicle_state(out.plan.states[1], t + ts)
    budget = params.companion.tick_s
    worst, med = max(tick_s_list), statistics.median(tick_s_list)
    margin = budget - worst
    good = statuses.get(GuidanceStatus.OK.value, 0) + statuses.get(GuidanceStatus.SUBOPTIMAL.value, 0)
    data = {"build_s": build_s, "median_tick_s": med, "worst_tick_s": worst, "budget_s": budget,
            "margin_s": margin, "statuses": statuses, "backend": nmpc.backend}
    slot_txt = f", {n_slots} zone slot(s)" if n_slots else ""
    detail = (f"{nmpc.solver_name} ({nmpc.backend}{slot_txt}) built in {build_s:.1f} s; {ticks} ticks: "
              f"median {med * 1e3:.1f} ms, worst {worst * 1e3:.1f} ms of the {budget * 1e3:.0f} ms "
              f"budget: margin {margin * 1e3:.0f} ms ({100 * margin / budget:.0f}%)")
    problems = []
    if good < ticks:
        bad = {s: c for s, c in statuses.items() if s not in ("ok", "suboptimal")}
        problems.append(f"the sample problem was not solved on every tick: {bad}")
    if worst >= budget:
        problems.append(f"worst tick {worst * 1e3:.0f} ms exceeds the {budget * 1e3:.0f} ms tick "
                        "budget on this CPU")
    if nmpc.backend_note:
        detail += f" [{nmpc.backend_note}]"
    return Check("solver", FAIL if problems else PASS, detail, tuple(problems), data)


# --- 4. autopilot ----------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class ParamRule:
    name: str
    check: Callable[[float, Params], str | None]  # None: fine, else what is wrong
    unit: str


def _range(lo: Callable[[Params], float], hi: Callable[[Params], float], why: str) -> Callable[[float, Params], str | None]:
    def f(v: float, p: Params) -> str | None:
        a, b = lo(p), hi(p)
        return None if a <= v <= b else f"must be in [{a:g}, {b:g}] ({why})"
    return f


ARDUPILOT_RULES = (
    ParamRule("GUIDED_TIMEOUT", _range(
        lambda p: 2 * p.companion.tick_s, lambda p: 5.0,
        "longer than two ticks so one late tick is not a lapse; at most 5 s so a dead companion "
        "is noticed"), "s"),
    ParamRule("AIRSPEED_MIN", _range(
        lambda p: 5.0, lambda p: p.envelope.airspeed_min_m_s,
        "at or below envelope.airspeed_min_m_s, or CHANGE_SPEED is refused"), "m/s"),
    ParamRule("AIRSPEED_MAX", _range(
        lambda p: p.envelope.airspeed_max_m_s, lambda p: 80.0,
        "at or above envelope.airspeed_max_m_s, or CHANGE_SPEED is refused"), "m/s"),
    ParamRule("ROLL_LIMIT_DEG", _range(
        lambda p: p.envelope.bank_max_deg, lambda p: 75.0,
        "at or above envelope.bank_max_deg, or the autopilot clips the turns the NMPC plans"), "deg"),
)
# --- PX4 parameters: one verdict each (names, units and stock defaults from PX4's parameter
# reference, 1.14-1.15: COM_OF_LOSS_T 1 s, COM_OBL_RC_ACT 0, FW_AIRSPD_MIN 10 / MAX 20 / TRIM 15 /
# STALL 7 m/s, FW_R_LIM 50 deg, FW_P_LIM_MAX 30 deg)
PX4_STREAM_HZ = 10.0  # the PX4 adapter's setpoint stream (companion.adapters.px4.DEFAULT_STREAM_HZ)
OF_LOSS_MAX_S = 2.0  # a dead companion must be noticed this fast
# COM_OBL_RC_ACT (PX4 1.14+): what PX4 does when the setpoints stop for COM_OF_LOSS_T
OBL_ACTIONS = {0: "Position mode", 1: "Altitude mode", 2: "Stabilized", 3: "Return mode",
               4: "Land mode", 5: "Hold mode", 6: "Terminate", 7: "Disarm"}
OBL_SAFE = (3, 5)
F32_TOL = 1e-4  # PARAM_VALUE is a float32: 12.3 set on PX4 arrives as 12.30000019
OBL_FIX = "set COM_OBL_RC_ACT = 5 (Hold: loiter where it is) or 3 (Return)"


@dataclass(frozen=True, slots=True)
class Px4Rule:
    name: str
    unit: str
    check: Callable[[float, Params], tuple[str, str]]  # (PASS/WARN/FAIL, why, with the fix)


def _px4_of_loss(v: float, p: Params) -> tuple[str, str]:
    lo = 2.0 / PX4_STREAM_HZ
    if v <= lo + 1e-6:  # (PARAM_VALUE is a float32: 0.2 arrives as 0.200000003)
        return FAIL, (f"not longer than two setpoint periods ({lo:g} s at the adapter's "
                      f"{PX4_STREAM_HZ:g} Hz): one late setpoint drops OFFBOARD; set "
                      "COM_OF_LOSS_T = 1")
    if v > OF_LOSS_MAX_S:
        return FAIL, (f"a dead companion's last setpoint is flown for {v:g} s before PX4 fails "
                      f"safe (at most {OF_LOSS_MAX_S:g} s); set COM_OF_LOSS_T = 1")
    return PASS, f"longer than two setpoint periods ({lo:g} s), at most {OF_LOSS_MAX_S:g} s"


def _px4_obl_action(v: float, p: Params) -> tuple[str, str]:
    k = int(v) if float(v).is_integer() else -1
    name = OBL_ACTIONS.get(k)
    if name is None:
        return FAIL, f"is not an offboard-loss action PX4 knows (0-7); {OBL_FIX}"
    if k in OBL_SAFE:
        return PASS, f"{name}: the plane fails safe on its own when the companion stops"
    if k in (0, 1, 2):
        return WARN, (f"{name}: a manual mode, the plane flies on the RC sticks after an "
                      f"offboard loss (blind if nobody holds them); {OBL_FIX}")
    if k == 4:
        return WARN, (f"{name}: a fixed-wing lands wherever it is (over the city); {OBL_FIX}")
    return FAIL, f"{name}: ends the flight in the air; {OBL_FIX}"


def _px4_airspd_min(v: float, p: Params) -> tuple[str, str]:
    lo = p.envelope.airspeed_min_m_s
    if v > lo + F32_TOL:
        return FAIL, (f"above envelope.airspeed_min_m_s {lo:g} m/s: PX4 holds and hands back no "
                      f"slower than it; set FW_AIRSPD_MIN <= {lo:g} (or raise the envelope's)")
    return PASS, f"at or below envelope.airspeed_min_m_s {lo:g} m/s"


def _px4_airspd_max(v: float, p: Params) -> tuple[str, str]:
    hi = p.envelope.airspeed_max_m_s
    if v < hi - F32_TOL:
        return FAIL, (f"below envelope.airspeed_max_m_s {hi:g} m/s: PX4 clips the speeds the NMPC "
                      f"plans; set FW_AIRSPD_MAX >= {hi:g} (or lower the envelope's)")
    return PASS, f"at or above envelope.airspeed_max_m_s {hi:g} m/s"


def _px4_airspd_stall(v: float, p: Params) -> tuple[str, str]:
    env = p.envelope
    n = 1.0 / math.cos(math.radians(env.bank_max_deg))
    v_turn = v * math.sqrt(n)
    if v <= 0.0:
        return FAIL, "must be > 0: set FW_AIRSPD_STALL to the airframe's stall speed"
    if v_turn > env.airspeed_min_m_s + F32_TOL:
        return FAIL, (f"x sqrt(load factor {n:.2f} at bank_max {env.bank_max_deg:g} deg) = "
                      f"{v_turn:.1f} m/s is above envelope.airspeed_min_m_s "
                      f"{env.airspeed_min_m_s:g} m/s: the steepest allowed turn at the slowest "
                      f"allowed speed stalls; raise airspeed_min_m_s to >= {v_turn:.1f} or lower "
                      "bank_max_deg (or correct FW_AIRSPD_STALL if the airframe stalls slower)")
    return PASS, (f"x sqrt(load factor {n:.2f} at bank_max {env.bank_max_deg:g} deg) = "
                  f"{v_turn:.1f} m/s <= envelope.airspeed_min_m_s {env.airspeed_min_m_s:g} m/s: "
                  "no stall in the steepest allowed turn")


def _px4_airspd_trim(v: float, p: Params) -> tuple[str, str]:
    """The hand-back (DO_ORBIT at r_d, no speed given) circles at trim: a trim speed whose
    tightest turn at the envelope's bank is wider than r_d circles wide of the orbit."""
    if v <= 0.0:
        return FAIL, "must be > 0: set FW_AIRSPD_TRIM to the airframe's cruise speed"
    r_d, b = p.orbit.r_d_m, p.envelope.bank_max_deg
    turn = v / bank_to_turn_rate(math.radians(b), v)
    if turn > r_d + F32_TOL:
        return WARN, (f"turns no tighter than {turn:.0f} m at bank_max {b:g} deg, wider than the "
                      f"{r_d:g} m orbit PX4 is handed back (DO_ORBIT flies at trim): it circles "
                      f"wide of the orbit; trim <= {math.sqrt(r_d * G_M_S2 * math.tan(math.radians(b))):.1f} "
                      "m/s keeps it")
    return PASS, (f"its tightest turn at bank_max {b:g} deg, {turn:.0f} m, fits the {r_d:g} m "
                  "orbit PX4 is handed back (DO_ORBIT flies at trim)")


def _px4_roll_lim(v: float, p: Params) -> tuple[str, str]:
    b = p.envelope.bank_max_deg
    if v < b - F32_TOL:
        return WARN, (f"below envelope.bank_max_deg {b:g} deg: the attitude method's setpoints "
                      "bypass it, but --px4-method position and Hold turn no steeper; set "
                      f"FW_R_LIM >= {b:g}")
    return PASS, f"at or above envelope.bank_max_deg {b:g} deg"


def _px4_pitch_lim(v: float, p: Params) -> tuple[str, str]:
    env = p.envelope
    ratio = env.climb_max_m_s / env.airspeed_min_m_s
    if ratio >= 1.0:
        return FAIL, (f"envelope.climb_max_m_s {env.climb_max_m_s:g} m/s is not below "
                      f"airspeed_min_m_s {env.airspeed_min_m_s:g} m/s: fix the envelope")
    need = math.degrees(math.asin(ratio))
    if v < need - F32_TOL:
        return FAIL, (f"below asin(climb_max {env.climb_max_m_s:g} / airspeed_min "
                      f"{env.airspeed_min_m_s:g}) = {need:.1f} deg, the pitch the envelope's "
                      f"climb needs at its slowest speed; set FW_P_LIM_MAX >= {math.ceil(need):g} "
                      "(or lower envelope.climb_max_m_s)")
    return PASS, (f"at or above {need:.1f} deg, the pitch of the envelope's climb at its slowest "
                  "speed")


PX4_RULES = (
    Px4Rule("COM_OF_LOSS_T", "s", _px4_of_loss),
    Px4Rule("COM_OBL_RC_ACT", "", _px4_obl_action),
    Px4Rule("FW_AIRSPD_MIN", "m/s", _px4_airspd_min),
    Px4Rule("FW_AIRSPD_MAX", "m/s", _px4_airspd_max),
    Px4Rule("FW_AIRSPD_STALL", "m/s", _px4_airspd_stall),
    Px4Rule("FW_AIRSPD_TRIM", "m/s", _px4_airspd_trim),
    Px4Rule("FW_R_LIM", "deg", _px4_roll_lim),
    Px4Rule("FW_P_LIM_MAX", "deg", _px4_pitch_lim),
)
MIN_FIRMWARE = {"ardupilot": (4, 5, 0), "px4": (1, 14, 0)}
KIND_NAMES = {"ardupilot": "ArduPilot", "px4": "PX4"}


def _kind_of(autopilot: int) -> str:
    from pymavlink import mavutil

    m = mavutil.mavlink
    return {m.MAV_AUTOPILOT_ARDUPILOTMEGA: "ardupilot", m.MAV_AUTOPILOT_PX4: "px4"}.get(
        autopilot, f"autopilot type {autopilot}")


def param_as_float(msg: Any, kind: str) -> float:
    """PARAM_VALUE's value: ArduPilot casts integers to float, PX4 sends their bytes."""
    from pymavlink import mavutil

    m = mavutil.mavlink
    v = float(msg.param_value)
    if kind == "px4" and msg.param_type in (m.MAV_PARAM_TYPE_INT32, m.MAV_PARAM_TYPE_UINT32,
                                            m.MAV_PARAM_TYPE_INT16, m.MAV_PARAM_TYPE_INT8,
                                            m.MAV_PARAM_TYPE_UINT8, m.MAV_PARAM_TYPE_UINT16):
        return float(struct.unpack("<i", struct.pack("<f", v))[0])
    return v


class _Probe:
    """A short-lived pymavlink connection for the checks (the service must not be running)."""

    def __init__(self, conn_text: str, signing: Any = None) -> None:
        from pymavlink import mavutil

        from companion.mavlink_link import COMPANION_COMPONENT, parse_connection

        spec = parse_connection(conn_text)
        kwargs: dict[str, Any] = {"source_system": 1, "source_component": COMPANION_COMPONENT,
                                  "dialect": "ardupilotmega", "robust_parsing": True}
        if spec.kind == "serial":
            kwargs["baud"] = spec.baud
        if spec.kind == "tcp":
            kwargs["retries"] = 0
        self.spec = spec
        self.m = mavutil.mavlink
        self.conn = mavutil.mavlink_connection(spec.pymavlink_device(), **kwargs)
        self.signing = signing  # a companion.signing.SigningConfig, or None
        if signing is not None:
            from companion.signing import enable_signing

            try:
                enable_signing(self.conn, signing)
            except Exception:
                self.conn.close()
                raise
        self._hb_at = -math.inf
        self.target = (1, 1)

    def heartbeat(self) -> None:
        if time.monotonic() - self._hb_at >= 1.0:
            self._hb_at = time.monotonic()
            self.conn.mav.heartbeat_send(self.m.MAV_TYPE_ONBOARD_CONTROLLER,
                                         self.m.MAV_AUTOPILOT_INVALID, 0, 0, self.m.MAV_STATE_ACTIVE)

    def wait(self, pred: Callable[[Any], bool], timeout_s: float,
             resend: Callable[[], None] | None = None, every_s: float = 1.0) -> Any:
        deadline = time.monotonic() + timeout_s
        last = -math.inf
        while time.monotonic() < deadline:
            self.heartbeat()
            if resend is not None and time.monotonic() - last >= every_s:
                last = time.monotonic()
                resend()
            msg = self.conn.recv_match(blocking=True, timeout=0.1)
            if msg is not None and msg.get_type() != "BAD_DATA" and pred(msg):
                return msg
        return None

    def close(self) -> None:
        self.conn.close()


def check_autopilot(conn_text: str, params: Params | None, expected_kind: str,
                    timeout_s: float = 10.0, signing_key: str | Path | None = None,
                    allow_unsigned: bool = False) -> Check:
    """``signing_key``: a MAVLink2 signing key file (``companion.signing.load_signing``); the
    probe then signs and, unless ``allow_unsigned``, refuses unsigned replies, like ``run``."""
    name = "autopilot"
    if params is None:
        return Check(name, SKIP, "needs valid params (the ranges come from the envelope)")
    if expected_kind not in KIND_NAMES:
        return _fail(name, f"--autopilot must be ardupilot or px4, got {expected_kind!r}")
    from companion.mavlink_link import LinkConfigError
    from companion.signing import SigningError, load_signing

    signing = None
    if signing_key:
        try:
            signing = load_signing(signing_key, require_signed=not allow_unsigned)
        except SigningError as exc:
            return _fail(name, f"signing key unusable: {exc}")
    try:
        probe = _Probe(conn_text, signing)
    except LinkConfigError as exc:
        return _fail(name, str(exc))
    except Exception as exc:  # port missing, permission denied, address in use
        return _fail(name, f"cannot open {conn_text}: {type(exc).__name__}: {exc}")
    try:
        return _check_autopilot(probe, params, expected_kind, timeout_s)
    finally:
        probe.close()


def _check_autopilot(probe: _Probe, params: Params, expected: str, timeout_s: float) -> Check:
    m = probe.m
    name = "autopilot"
    hb = probe.wait(lambda x: x.get_type() == "HEARTBEAT" and x.autopilot != m.MAV_AUTOPILOT_INVALID
                    and x.type not in (m.MAV_TYPE_GCS, m.MAV_TYPE_ONBOARD_CONTROLLER), timeout_s)
    if hb is None:
        trouble = _signing_trouble(probe)
        if trouble:
            return _fail(name, f"no autopilot heartbeat accepted on {probe.spec} within "
                         f"{timeout_s:g} s: {trouble}", **_signing_data(probe))
        hint = ("; if the autopilot requires MAVLink2 signing, give --signing-key FILE"
                if probe.signing is None else
                f"; or a signing key it does not hold: the probe signs with {probe.signing.source}"
                ", which an autopilot with another key ignores (over UDP it then never answers)")
        return _fail(name, f"no autopilot heartbeat on {probe.spec} within {timeout_s:g} s "
                     f"(wiring, baud rate, SERIALn_PROTOCOL, or the service holding the port?{hint})")
    sysid, compid = hb.get_srcSystem(), hb.get_srcComponent()
    probe.target = (sysid, compid)
    probe.conn.mav.srcSystem = sysid
    kind = _kind_of(hb.autopilot)
    problems: list[str] = []
    if kind != expected:
        return _fail(name, f"expected {KIND_NAMES[expected]}, but system {sysid} is "
                     f"{KIND_NAMES.get(kind, kind)} (heartbeat autopilot {hb.autopilot})",
                     f"wrong autopilot kind: set RELAY_AUTOPILOT / --autopilot {kind}"
                     if kind in KIND_NAMES else "unsupported autopilot")
    if hb.type != m.MAV_TYPE_FIXED_WING:
        problems.append(f"vehicle type {hb.type} is not MAV_TYPE_FIXED_WING ({m.MAV_TYPE_FIXED_WING})")
    ver = probe.wait(
        lambda x: x.get_type() == "AUTOPILOT_VERSION", min(timeout_s, 3.0),
        resend=lambda: probe.conn.mav.command_long_send(
            sysid, compid, m.MAV_CMD_REQUEST_MESSAGE, 0, m.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
            0, 0, 0, 0, 0, 0))
    fw = "firmware unknown"
    if ver is None:
        problems.append("no AUTOPILOT_VERSION answer to MAV_CMD_REQUEST_MESSAGE: firmware unknown")
    else:
        v = int(ver.flight_sw_version)
        triple = ((v >> 24) & 0xFF, (v >> 16) & 0xFF, (v >> 8) & 0xFF)
        fw = "firmware " + ".".join(map(str, triple))
        if triple < MIN_FIRMWARE[kind]:
            problems.append(f"{fw} is older than the supported "
                            f"{'.'.join(map(str, MIN_FIRMWARE[kind]))}")
    values: dict[str, float] = {}
    items: list[tuple[str, str]] = []
    for rule in ARDUPILOT_RULES if kind == "ardupilot" else PX4_RULES:
        msg = _read_param(probe, rule.name, min(timeout_s, 3.0))
        if msg is None:
            missing = f"{rule.name}: no PARAM_VALUE answer (parameter missing on this firmware?)"
            if isinstance(rule, Px4Rule):
                items.append((FAIL, missing))
            else:
                problems.append(missing)
            continue
        val = param_as_float(msg, kind)
        values[rule.name] = val
        if isinstance(rule, Px4Rule):
            verdict, why = (rule.check(val, params) if math.isfinite(val)
                            else (FAIL, "is not a finite number"))
            items.append((verdict, f"{rule.name} = {val:g}{' ' + rule.unit if rule.unit else ''} "
                                   f"{why}"))
            continue
        bad = rule.check(val, params) if math.isfinite(val) else "is not a finite number"
        if bad:
            problems.append(f"{rule.name} = {val:g} {rule.unit} {bad}")
    units = {r.name: r.unit for r in (*ARDUPILOT_RULES, *PX4_RULES)}
    shown = ", ".join(f"{k} {v:g}{' ' + units[k] if units[k] else ''}" for k, v in values.items())
    detail = f"{KIND_NAMES[kind]} fixed-wing system {sysid}, {fw}; {shown or 'no parameters read'}"
    sig = probe.conn.mav.signing
    if probe.signing is not None and sig.goodsig_count:
        detail += (f"; MAVLink2 signed ({sig.goodsig_count} signed messages verified, "
                   f"{sig.reject_count + sig.badsig_count} refused)")
    elif probe.signing is not None and sig.badsig_count:  # (--signing-allow-unsigned let them in)
        problems.append(_signing_trouble(probe))
    elif probe.signing is not None:  # only with --signing-allow-unsigned can this be reached
        detail += ("; our requests signed, but the autopilot's replies are unsigned (signing is "
                   "off on it; accepted because of --signing-allow-unsigned)")
    elif sig.sig_count and problems:
        problems.insert(0, f"the autopilot signs its messages ({sig.sig_count} signed heard) "
                        "and ignores unsigned requests: give --signing-key FILE")
    data = {"kind": kind, "sysid": sysid, "params": values, "firmware": fw,
            **_signing_data(probe)}
    verdicts = {v for v, _ in items}
    verdict = (FAIL if problems or FAIL in verdicts else WARN if WARN in verdicts else PASS)
    return Check(name, verdict, detail, tuple(problems), data, tuple(items))


def _signing_data(probe: _Probe) -> dict[str, Any]:
    from companion.signing import signing_counters

    if probe.signing is None:
        return {"signing": False, "signed_heard": int(probe.conn.mav.signing.sig_count)}
    return {"signing": True, **signing_counters(probe.conn)}


def _signing_trouble(probe: _Probe) -> str:
    """Why nothing was accepted, if signing is the reason (else "")."""
    sig = probe.conn.mav.signing
    if probe.signing is None:
        return ""
    if sig.badsig_count:
        return (f"{sig.badsig_count} messages from it failed the signature check: the key in "
                f"{probe.signing.source} is not the autopilot's (wrong --signing-key)")
    if sig.reject_count:
        return (f"{sig.reject_count} unsigned messages from it refused: the autopilot does not "
                "sign (set the same key on it, or --signing-allow-unsigned while migrating)")
    return ""


def _read_param(probe: _Probe, name: str, timeout_s: float) -> Any:
    """PARAM_REQUEST_READ by name (re-sent each second) -> the matching PARAM_VALUE or None."""
    sysid, compid = probe.target

    def matches(x: Any) -> bool:
        return bool(x.get_type() == "PARAM_VALUE" and x.param_id == name)

    def ask() -> None:
        probe.conn.mav.param_request_read_send(sysid, compid, name.encode(), -1)

    return probe.wait(matches, timeout_s, resend=ask)


# --- 5. zenoh --------------------------------------------------------------------------------
def check_zenoh(opts: Any, mission: str | None, timeout_s: float = 5.0) -> Check:
    from companion import messages
    from companion.zenoh_session import ZenohConfigError, build_config, open_session

    name = "zenoh"
    try:
        conf = build_config(opts)
        endpoints = list(_json_list(conf.get_json("connect/endpoints")))
    except ZenohConfigError as exc:
        return _fail(name, str(exc))
    if not endpoints:
        return _fail(name, "no Zenoh endpoint to reach: set connect.endpoints in the Zenoh config "
                     "(RELAY_ZENOH_CONFIG) or pass --connect tcp/HOST:PORT")
    try:
        session = open_session(opts)
    except Exception as exc:  # client mode fails to open when nothing answers
        return _fail(name, f"cannot reach {', '.join(endpoints)}: {exc}".split(" at /")[0])
    try:
        clock = MonotonicClock()
        deadline = clock.now() + timeout_s
        routers: list[str] = []
        peers: list[str] = []
        while clock.now() < deadline:
            routers = [str(z) for z in session.info.routers_zid()]
            peers = [str(z) for z in session.info.peers_zid()]
            if routers or peers:
                break
            clock.sleep_until(clock.now() + 0.05)
        if not (routers or peers):
            return _fail(name, f"no Zenoh router or peer reachable at {', '.join(endpoints)} "
                         f"within {timeout_s:g} s")
        gcs = ""
        if mission:
            got = list(session.liveliness().get(messages.key_alive_gcs(mission), timeout=0.5))
            gcs = "; GCS alive" if any(r.ok is not None for r in got) else \
                "; GCS liveliness token not seen (is relay-gcs up?)"
        return Check(name, PASS, f"{len(routers)} router(s), {len(peers)} peer(s) reachable via "
                     f"{', '.join(endpoints)}{gcs}", data={"routers": routers, "peers": peers})
    finally:
        session.close()  # type: ignore[no-untyped-call]


def _json_list(raw: Any) -> list[str]:
    import json

    v = json.loads(raw) if isinstance(raw, str) else raw
    if isinstance(v, dict):  # per-mode form {"router": [...], "peer": [...]}
        return [str(e) for lst in v.values() for e in (lst or [])]
    return [str(e) for e in (v or [])]
