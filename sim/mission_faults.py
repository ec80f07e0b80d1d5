"""Process faults inside the multi-process SITL mission: kill a part, restart it, record it.

A fault is ``TARGET@AT+DOWN`` (``relay-sim mission case1 --fault gcs@20+5 --fault
uav2@30+3``): at mission time AT (seconds after route time 0, simulator time) the target
process is killed with SIGKILL (what a crash looks like: no clean-up, its Zenoh session and
liveliness tokens vanish when the router sees the socket close), and DOWN simulator seconds
later the same command line is started again. Targets:

- ``gcs``: the GCS bridge's convoy-track publisher (``relay-gcs convoy``);
- ``uav1`` / ``uav2``: that following UAV's companion (``relay-companion run``).

While a restarted process boots the world runs at real time (``RESTART_PACE``), so its
start-up (interpreter, imports, Zenoh, the NMPC build) costs the simulator what it would cost
in flight, not ``speedup`` times as much; the pace goes back once the process is heard again
(a new track on Zenoh, or the companion's status with a fresh tick count).

:class:`FaultRunner` is polled by :func:`sim.mission.run_mission`'s main loop and records
each event (simulator times of kill, restart, up again; pids) and every companion's state
changes as seen on Zenoh. :func:`fault_summary` turns the events, the companions' tick logs
(state and command every tick) and the ground truth into the report's ``faults`` section:
per fault and UAV the ticks in each state down / booting / after, the state changes, the
longest gap in commands, time to re-engage, hand-backs, commands outside the envelope, the
restarted companion's command step, and out-of-communication samples in the fault window.
"""

from __future__ import annotations

import itertools
import json
import math
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

TARGETS = {"gcs": "convoy", "uav1": "companion-uav1", "uav2": "companion-uav2"}
TARGET_HELP = ("gcs (relay-gcs convoy, the track publisher), uav1 / uav2 (that UAV's "
               "relay-companion run)")
RESTART_PACE = 1.0  # x real time while a restarted process boots
RECOVER_S = 10.0  # simulator seconds after "up again" kept in the fault window
BOOT_TIMEOUT_S = 90.0  # wall seconds a restarted process may take to be heard again


class FaultError(ValueError):
    """A bad fault or schedule (the message says which and how to write it)."""


@dataclass(frozen=True, slots=True)
class KillRestart:
    """Kill ``target`` (SIGKILL) at mission time ``at_s``; restart it ``down_s`` later."""

    target: str
    at_s: float
    down_s: float

    def __post_init__(self) -> None:
        me = f"{self.target}@{self.at_s}+{self.down_s}"
        if self.target not in TARGETS:
            raise FaultError(f"fault {me}: unknown target {self.target!r}; one of "
                             f"{TARGET_HELP}")
        for what, v in (("AT", self.at_s), ("DOWN", self.down_s)):
            if not isinstance(v, int | float) or not math.isfinite(v):
                raise FaultError(f"fault {me}: {what} must be a finite number of seconds")
        if self.at_s < 0:
            raise FaultError(f"fault {me}: AT {self.at_s:g} s is before route time 0")
        if self.down_s <= 0:
            raise FaultError(f"fault {me}: DOWN must be > 0 s (a kill is always followed "
                             "by a restart)")

    @property
    def child(self) -> str:
        return TARGETS[self.target]

    @property
    def up_s(self) -> float:
        return self.at_s + self.down_s

    def __str__(self) -> str:  # the spelling parse_fault reads (run.json stores it so)
        return f"{self.target}@{self.at_s:g}+{self.down_s:g}"


def parse_fault(text: str) -> KillRestart:
    """``TARGET@AT+DOWN`` (seconds), e.g. ``gcs@20+5``, ``uav2@30+3``."""
    form = (f"fault {text!r}: expected TARGET@AT+DOWN (seconds of mission time), e.g. "
            f"gcs@20+5 or uav2@30+3; TARGET is {TARGET_HELP}")
    target, sep, rest = text.strip().partition("@")
    if not sep or "+" not in rest:
        raise FaultError(form)
    a, _, d = rest.partition("+")
    try:
        at_s, down_s = float(a), float(d)
    except ValueError:
        raise FaultError(form) from None
    if target not in TARGETS:
        raise FaultError(f"fault {text!r}: unknown target {target!r}; one of {TARGET_HELP}")
    return KillRestart(target, at_s, down_s)


def check_schedule(faults: tuple[KillRestart, ...], duration_s: float) -> None:
    """Each restart inside the mission; one fault at a time per target."""
    for f in faults:
        if not isinstance(f, KillRestart):
            raise FaultError(f"not a fault: {f!r} (use sim.mission_faults.KillRestart)")
        if f.up_s >= duration_s:
            raise FaultError(f"fault {f}: the restart at {f.up_s:g} s is not before the end "
                             f"of the {duration_s:g} s mission")
    by_target: dict[str, list[KillRestart]] = {}
    for f in faults:
        by_target.setdefault(f.target, []).append(f)
    for fs in by_target.values():
        fs.sort(key=lambda f: f.at_s)
        for a, b in itertools.pairwise(fs):
            if b.at_s < a.up_s + RECOVER_S:
                raise FaultError(f"faults {a} and {b}: the same target again less than "
                                 f"{RECOVER_S:g} s after its restart")


class FaultRunner:
    """Kills and restarts children on simulator time; polled from the mission's loop."""

    def __init__(self, faults: tuple[KillRestart, ...], kids: Any, hub: Any, t0_sim_s: float,
                 pace: str, send_world: Callable[[str], None],
                 say: Callable[[str], None], followers: tuple[str, ...]) -> None:
        self.kids = kids
        self.hub = hub
        self.t0 = t0_sim_s
        self.pace = pace
        self.send_world = send_world
        self.say = say
        self.followers = followers
        self.slow = pace == "max" or float(pace) > RESTART_PACE
        self.events: list[dict[str, Any]] = [{"fault": str(f), "target": f.target, "child": f.child, "at_s": f.at_s,
                        "down_s": f.down_s, "phase": "pending"} for f in faults]
        self._faults = list(faults)
        self._mark: dict[int, Any] = {}
        self._slowed = False
        self.timeline: list[dict[str, Any]] = []
        self._last: dict[str, tuple[str, str]] = {}

    def _child(self, name: str) -> Any:
        return next(c for c in self.kids.children if c.name == name)

    def poll(self, sim_t: float) -> None:
        self._watch(sim_t)
        for i, (f, ev) in enumerate(zip(self._faults, self.events)):
            if ev["phase"] == "pending" and sim_t >= self.t0 + f.at_s:
                c = self._child(f.child)
                self._mark[i] = self._marker(f)
                ev.update(phase="down", kill_sim_s=sim_t, old_pid=c.proc.pid,
                          exit_code=self.kids.kill(c))
                self.say(f"fault {f}: killed {f.child} (pid {c.proc.pid}, SIGKILL) at "
                         f"t={sim_t - self.t0:.1f} s")
            elif ev["phase"] == "down" and sim_t >= ev["kill_sim_s"] + f.down_s:
                new = self.kids.restart(self._child(f.child))
                ev.update(phase="booting", restart_sim_s=sim_t, new_pid=new.proc.pid,
                          restart_wall=time.monotonic())
                self.say(f"fault {f}: restarted {f.child} (pid {new.proc.pid}) at "
                         f"t={sim_t - self.t0:.1f} s")
            elif ev["phase"] == "booting":
                waited = time.monotonic() - ev["restart_wall"]
                if self._ready(f, i) or waited > BOOT_TIMEOUT_S:
                    ok = waited <= BOOT_TIMEOUT_S
                    ev.update(phase="up" if ok else "not_heard", up_sim_s=sim_t if ok else None,
                              boot_wall_s=round(waited, 3))
                    ev.pop("restart_wall")
                    self.say(f"fault {f}: {f.child} " + (
                        f"heard again at t={sim_t - self.t0:.1f} s ({waited:.1f} s wall)" if ok
                        else f"not heard within {BOOT_TIMEOUT_S:g} s of its restart"))
        booting = any(ev["phase"] == "booting" for ev in self.events)
        if self.slow and booting != self._slowed:
            self._slowed = booting
            self.send_world(f"go {RESTART_PACE:g}" if booting else f"go {self.pace}")

    def _marker(self, f: KillRestart) -> Any:
        """What says the restarted process is up: more tracks / a lower tick count."""
        if f.target == "gcs":
            return self.hub.tracks
        st = self.hub.status_of(f.target) or {}
        return int(st.get("counters", {}).get("ticks", 1 << 30))

    def _ready(self, f: KillRestart, i: int) -> bool:
        if f.target == "gcs":
            return bool(self.hub.tracks > self._mark[i])
        st = self.hub.status_of(f.target) or {}
        return bool(int(st.get("counters", {}).get("ticks", 1 << 30)) < self._mark[i])

    def _watch(self, sim_t: float) -> None:
        """Every companion's state changes as its status on Zenoh says them."""
        for name in self.followers:
            st = self.hub.status_of(name)
            if st is None:
                continue
            key = (str(st["state"]), str(st["reason"]))
            if self._last.get(name) != key:
                self._last[name] = key
                self.timeline.append({"t_s": round(sim_t - self.t0, 2), "uav": name,
                                      "state": key[0], "reason": key[1]})

    def record(self) -> dict[str, Any]:
        for ev in self.events:
            ev.pop("restart_wall", None)
        return {"events": self.events, "status_timeline": self.timeline}


# --- the report's faults section ------------------------------------------------------------
def _segments(path: Path) -> list[list[dict[str, Any]]]:
    """The tick log split per process (a restarted companion counts ticks from 1 again)."""
    segs: list[list[dict[str, Any]]] = []
    prev = math.inf
    try:
        lines = path.read_text().splitlines()
    except OSError:
        return segs
    for line in lines:
        try:
            r = json.loads(line)
        except ValueError:
            continue
        if not segs or int(r.get("tick", 0)) <= prev:
            segs.append([])
        prev = int(r.get("tick", 0))
        segs[-1].append(r)
    return segs


# what the adapters log as sent (kind, field): ArduPlane roll override / PX4 attitude+thrust
ROLL = (("attitude_override", "roll_rad"), ("attitude_thrust", "roll_rad"))
SPEED = (("change_speed", "airspeed_m_s"), ("attitude_thrust", "airspeed_cmd_m_s"))


def _sent(row: dict[str, Any], what: tuple[tuple[str, str], ...]) -> float | None:
    for s in row.get("sent", []):
        for kind, key in what:
            if s.get("kind") == kind and key in s:
                return float(s[key])
    return None


def _outside_envelope(rows: list[dict[str, Any]], env: Any) -> int:
    bad = 0
    lim = math.radians(env.bank_max_deg) + 1e-4  # (the log rounds to 4 dp)
    for r in rows:
        roll = _sent(r, ROLL)
        v = _sent(r, SPEED)
        if roll is not None and abs(roll) > lim:
            bad += 1
        if v is not None and not env.airspeed_min_m_s - 1e-3 <= v <= env.airspeed_max_m_s + 1e-3:
            bad += 1
    return bad


def _per_uav(rows: list[dict[str, Any]], ev: dict[str, Any], t0: float, hi: float,
             env: Any) -> dict[str, Any]:
    kill, restart = ev["kill_sim_s"], ev.get("restart_sim_s", hi)
    up = ev.get("up_sim_s") or restart
    win = [r for r in rows if kill <= r["t"] <= hi]

    def states(lo: float, top: float) -> dict[str, int]:
        return dict(Counter(r["state"] for r in rows if lo <= r["t"] < top))

    changes, last = [], None
    for r in rows:
        if kill - 2.0 <= r["t"] <= hi and (r["state"], r["reasons"]) != last:
            last = (r["state"], r["reasons"])
            changes.append([round(r["t"] - t0, 2), r["state"], r["reasons"]])
    cmd_t = [r["t"] for r in win if "cmd" in r]
    gap = max((b - a for a, b in itertools.pairwise(cmd_t)), default=None)
    if cmd_t:
        gap = max(gap or 0.0, cmd_t[0] - kill, hi - cmd_t[-1])
    eng = next((r["t"] for r in rows if r["t"] >= up and r["state"] == "engaged"), None)
    return {
        "ticks_down": states(kill, restart), "ticks_booting": states(restart, up),
        "ticks_after": states(up, hi + 1e-9), "state_changes": changes,
        "commanded_ticks": len(cmd_t), "ticks_in_window": len(win),
        "longest_command_gap_s": None if gap is None else round(gap, 3),
        "engaged_after_up_s": None if eng is None else round(eng - up, 3),
        "handed_back": any(r["state"] == "handed_back" for r in win),
        "outside_envelope": _outside_envelope(win, env),
        "reasons_seen": sorted({x for r in win for x in r["reasons"]}),
        "max_roll_step_deg": max_roll_step(win),
    }


def max_roll_step(rows: list[dict[str, Any]]) -> float | None:
    """The largest change of the bank sent from one tick to the next (one process)."""
    prev: tuple[int, float] | None = None
    best: float | None = None
    for r in rows:
        v = _sent(r, ROLL)
        if v is None:
            continue
        if prev is not None and r["tick"] == prev[0] + 1:
            d = round(math.degrees(abs(v - prev[1])), 2)
            best = d if best is None else max(best, d)
        prev = (int(r["tick"]), v)
    return best


def _step(before: list[dict[str, Any]], after: list[dict[str, Any]]) -> dict[str, Any]:
    """The restarted companion's first commands against its last one before the kill."""
    def last_of(rows: list[dict[str, Any]], what: tuple[tuple[str, str], ...]) -> float | None:
        vals = [v for r in rows if (v := _sent(r, what)) is not None]
        return vals[-1] if vals else None

    def first_of(rows: list[dict[str, Any]], what: tuple[tuple[str, str], ...],
                 n: int = 1) -> list[float]:
        return [v for r in rows if (v := _sent(r, what)) is not None][:n]

    out: dict[str, Any] = {}
    roll_a = last_of(before, ROLL)
    roll_b = first_of(after, ROLL, 6)
    if roll_a is not None and roll_b:
        out["roll_before_deg"] = round(math.degrees(roll_a), 2)
        out["roll_first_deg"] = [round(math.degrees(v), 2) for v in roll_b]  # first 3 s
        out["roll_step_deg"] = round(math.degrees(abs(roll_b[0] - roll_a)), 2)
        seq = [roll_a, *roll_b]
        out["roll_max_step_first_deg"] = round(max(
            math.degrees(abs(b - a)) for a, b in itertools.pairwise(seq)), 2)
    wa = [r["cmd"][1] for r in before if "cmd" in r]
    wb = [r["cmd"][1] for r in after if "cmd" in r]
    if wa and wb:
        out["turn_rate_before_rad_s"], out["turn_rate_first_rad_s"] = wa[-1], wb[0]
        out["turn_rate_step_rad_s"] = round(abs(wb[0] - wa[-1]), 4)
    va = last_of(before, SPEED)
    vb = first_of(after, SPEED)
    if va is not None and vb:
        out["airspeed_step_m_s"] = round(abs(vb[0] - va), 3)
    return out


def fault_summary(run: Any) -> dict[str, Any]:
    """The report's ``faults`` section (empty events when the mission had none)."""
    rec = getattr(run, "faults", None) or {}
    events = rec.get("events", [])
    t0, end = run.t0_sim_s, run.t0_sim_s + run.duration_s
    s = run.truth.samples
    ids = run.truth.ids
    env = run.params.envelope
    segs = {name: _segments(path) for name, path in run.logs.items() if name != "truth"}
    out = []
    for ev in events:
        row: dict[str, Any] = {k: v for k, v in ev.items() if k != "phase"}
        row["result"] = ev.get("phase")
        if "kill_sim_s" not in ev:
            out.append(row)
            continue
        up = ev.get("up_sim_s") or ev.get("restart_sim_s") or ev["kill_sim_s"]
        later = [e["kill_sim_s"] for e in events if e.get("kill_sim_s", -1) > ev["kill_sim_s"]]
        hi = min([up + RECOVER_S, end, *later])  # up to the next fault's kill at most
        row["window_s"] = [round(ev["kill_sim_s"] - t0, 2), round(hi - t0, 2)]
        for k in ("kill_sim_s", "restart_sim_s", "up_sim_s"):
            if ev.get(k) is not None:
                row[k.replace("_sim_s", "_s")] = round(ev[k] - t0, 2)
        if ev.get("up_sim_s") is not None:
            row["track_or_status_gap_s"] = round(ev["up_sim_s"] - ev["kill_sim_s"], 2)
        row["uavs"] = {}
        for name, sg in segs.items():
            rows = [r for seg in sg for r in seg]
            row["uavs"][name] = _per_uav(rows, ev, t0, hi, env)
        tgt = ev["target"]
        if tgt in segs:
            sg = segs[tgt]
            before = [r for seg in sg for r in seg if r["t"] < ev["kill_sim_s"]]
            after = [r for seg in sg for r in seg if r["t"] >= ev.get("restart_sim_s", end)]
            row["restart_step"] = _step(before, after)
            row["processes_in_tick_log"] = len(sg)
        win = [k for k, t in enumerate(s.t_s) if ev["kill_sim_s"] <= t0 + t <= hi]
        cols = [s.in_comm.get(i, []) for i in ids]
        row["out_of_comm_window"] = {
            "samples": len(win),
            "per_uav": [sum(1 for k in win if k < len(c) and not c[k]) for c in cols],
            "both": sum(1 for k in win if all(k < len(c) and not c[k] for c in cols))}
        out.append(row)
    per, both = run.truth.out_counts()
    totals = {name: dict(Counter(r["state"] for seg in sg for r in seg
                                 if t0 <= r["t"] <= end)) for name, sg in segs.items()}
    steps = {name: max((x for seg in sg if (x := max_roll_step(
        [r for r in seg if t0 <= r["t"] <= end])) is not None), default=None)
        for name, sg in segs.items()}
    return {"events": out, "status_timeline": rec.get("status_timeline", []),
            "out_of_comm_run": [*per, both], "samples": len(s.t_s), "ticks_by_state": totals,
            "max_roll_step_deg": steps}


def markdown(section: dict[str, Any]) -> str:
    lines = ["", "## Faults", ""]
    if not section["events"]:
        return "\n".join([*lines, "- none injected", ""])
    for ev in section["events"]:
        lines.append(f"- `{ev['fault']}` ({ev['child']}): {ev.get('result')}; killed at "
                     f"{ev.get('kill_s', '-')} s, restarted {ev.get('restart_s', '-')} s, heard "
                     f"again {ev.get('up_s', '-')} s (boot {ev.get('boot_wall_s', '-')} s wall)")
        for name, u in ev.get("uavs", {}).items():
            lines.append(f"  - {name}: down {u['ticks_down']}, booting {u['ticks_booting']}, "
                         f"after {u['ticks_after']}; longest command gap "
                         f"{u['longest_command_gap_s']} s; engaged {u['engaged_after_up_s']} s "
                         f"after; hand-back {u['handed_back']}; outside envelope "
                         f"{u['outside_envelope']}")
        if ev.get("restart_step"):
            lines.append(f"  - first commands after the restart: {ev['restart_step']}")
        oc = ev.get("out_of_comm_window")
        if oc:
            lines.append(f"  - out of communication in the window: "
                         f"{'/'.join(map(str, oc['per_uav']))} ({oc['both']}) of "
                         f"{oc['samples']} samples")
    oc = section["out_of_comm_run"]
    lines.append(f"- whole run: out of communication {oc[0]}/{oc[1]} ({oc[2]}) of "
                 f"{section['samples']} samples; ticks by state {section['ticks_by_state']}")
    return "\n".join(lines) + "\n"


def add_to_report(run: Any, doc: dict[str, Any]) -> dict[str, Any]:
    """Put the faults section into metrics.json and report.md of a written report."""
    out = run.config.out_dir
    doc["faults"] = fault_summary(run)
    (out / "metrics.json").write_text(json.dumps(doc, indent=2, default=str) + "\n")
    rep = out / "report.md"
    text = rep.read_text() if rep.is_file() else ""
    rep.write_text(text.split("\n## Faults\n")[0].rstrip("\n") + "\n" + markdown(doc["faults"]))
    return doc
