"""``relay-sim mission``: fly a case in SITL, every part a separate process, and report it.

Examples::

    relay-sim mission case1                          # NMPC, ArduPlane personality, 4x real time
    relay-sim mission case2 --guidance lvfg --personality px4 --wind 5,270,light
    relay-sim mission case1 --realtime --duration 30 --out build/missions/try
    relay-sim mission all                            # 3 cases x {LVFG, NMPC}: Table II vs paper
    relay-sim mission case1 --fault gcs@20+5 --fault uav2@40+3   # kill + restart processes
    relay-sim mission all --repeat 5                 # each of the six runs 5 times: medians
    relay-sim mission all --guidance nmpc --repeat 5 --personality px4   # the NMPC runs only
    relay-sim mission case3 --guidance nmpc --repeat 9                  # one case, 9 times

The orbit table is the cached one for the default map (built on first use; ``--table`` to
give another). Each run writes a report folder (metrics.json, report.md, plots/, logs/,
tlogs/); ``all`` also writes ``table2.md`` beside them. ``--repeat K`` (K > 1) flies every
case and law K times, interleaved (run 1 of each, then run 2, ...), into ``OUT/runN/CASE-LAW``
and writes ``OUT/table2.md`` / ``table2.json`` with the median, [min-max] and run count of
every figure (:mod:`sim.mission_repeat`).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

CASES = ("case1", "case2", "case3")


def _speedup(text: str) -> float | None:
    if text == "max":
        return None
    try:
        k = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--speedup {text!r}: a number or 'max'") from None
    if not (math.isfinite(k) and 0.1 <= k <= 100.0):
        raise argparse.ArgumentTypeError(f"--speedup {text!r} must be in 0.1..100 or 'max'")
    return k


def _wind(text: str) -> str:
    from sim.fdm import Wind

    try:
        Wind.parse(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def _xyz(text: str) -> tuple[float, float, float]:
    try:
        v = [float(s) for s in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--gcs {text!r}: X,Y[,Z] metres") from None
    if len(v) not in (2, 3) or not all(math.isfinite(a) for a in v):
        raise argparse.ArgumentTypeError(f"--gcs {text!r}: X,Y[,Z] metres")
    return (v[0], v[1], v[2] if len(v) == 3 else 10.0)


def _override(text: str) -> str:
    from sim.mission_params import parse_override

    try:
        parse_override(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def _fault(text: str) -> Any:
    from sim.mission_faults import FaultError, parse_fault

    try:
        return parse_fault(text)
    except FaultError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _repeat(text: str) -> int:
    from sim.mission_repeat import MAX_REPEAT

    try:
        k = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--repeat {text!r}: a whole number of runs, 1..{MAX_REPEAT}") from None
    if not 1 <= k <= MAX_REPEAT:
        raise argparse.ArgumentTypeError(
            f"--repeat {k} not in 1..{MAX_REPEAT} (one run of 'all', six SITL missions, "
            "takes 2.5-3.5 min)")
    return k


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"{text!r} must be a positive number")
    return v


def add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--personality", choices=["ardupilot", "px4"], default="ardupilot",
                   help="autopilot the emulated UAVs behave as (default ardupilot)")
    p.add_argument("--wind", type=_wind, default=None,
                   help="SPEED[,FROM_DEG[,none|light|moderate|severe]], e.g. 5,270,light")
    pace = p.add_mutually_exclusive_group()
    pace.add_argument("--realtime", action="store_true", help="fly at 1x real time")
    pace.add_argument("--speedup", type=_speedup, default=4.0,
                      help="K x real time once running, or 'max' (default 4)")
    p.add_argument("--duration", type=_positive, default=None,
                   help="mission seconds to fly (default: the whole route)")
    p.add_argument("--params", default=None, help="TOML parameters (default params/default.toml)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   dest="overrides", type=_override,
                   help="override one parameter for this mission, e.g. uav.tau_v_s=1.33 "
                        "(repeatable; not the sections the orbit table depends on)")
    p.add_argument("--table", default=None,
                   help="orbit table (default: build/tables cache for the default map)")
    p.add_argument("--gcs", type=_xyz, default=(20.0, 30.0, 10.0), metavar="X,Y[,Z]",
                   help="GCS antenna in local metres (relay point, monitor; default 20,30,10)")
    p.add_argument("--no-relay", action="store_true", help="no intermediate relay UAV")
    p.add_argument("--no-monitor", action="store_true", help="do not serve the operator monitor")
    p.add_argument("--monitor-port", type=int, default=0, help="monitor HTTP port (0: free)")
    p.add_argument("--no-plots", action="store_true", help="skip the plots in the report")
    p.add_argument("--monitor-shot", default=None, metavar="PNG",
                   help="save a picture of the operator monitor mid-mission (needs chromium); "
                        "for a set of runs, one per run as OUT/.../CASE-LAW/<PNG's name>")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.add_argument("--no-fly", default=None, metavar="FILE",
                   help="no-fly zone file for the companions (TOML; e.g. params/no-fly-case1.toml, "
                        "the paper's Fig. 8 zone); NMPC only")
    p.add_argument("--no-fly-via", choices=["file", "gcs"], default="file",
                   help="how the zones reach the companions: their --no-fly file (default) or "
                        "published by relay-gcs no-fly to companions run with --gcs-no-fly")
    p.add_argument("--no-fly-at", action="append", default=[], type=_no_fly_at, metavar="T:FILE",
                   dest="no_fly_at",
                   help="with --no-fly-via gcs: at route time T s the GCS's zone file becomes "
                        "FILE (a zone appears or is lifted in flight); repeatable")


def _no_fly_at(text: str) -> tuple[float, str]:
    from sim.mission_zones import parse_no_fly_at

    try:
        return parse_no_fly_at(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("case", nargs="?", default=None,
                   help="case1, case2, case3, a route file (CSV/GeoJSON), or 'all'")
    p.add_argument("--report-from", default=None, metavar="DIR",
                   help="do not fly: re-make the report of the finished mission in DIR")
    p.add_argument("--guidance", choices=["nmpc", "lvfg", "both"], default=None,
                   help="guidance law: nmpc, lvfg or both (default nmpc for one case, both "
                        "for 'all'; 'all --guidance nmpc' flies only the NMPC runs)")
    p.add_argument("--repeat", type=_repeat, default=1, metavar="K",
                   help="fly every run K times (1..20, default 1), interleaved, into "
                        "OUT/runN/CASE-LAW; table2.md gives median [min-max] per figure")
    p.add_argument("--fault", action="append", default=[], type=_fault, dest="faults",
                   metavar="TARGET@AT+DOWN",
                   help="kill a process (SIGKILL) AT s into the mission and restart it DOWN s "
                        "later; TARGET gcs (relay-gcs convoy), uav1 or uav2 (that companion); "
                        "repeatable, e.g. --fault gcs@20+5 --fault uav2@40+3")
    p.add_argument("--out", default=None,
                   help="report folder (default build/missions/CASE-GUIDANCE-PERSONALITY; "
                        "for 'all' the parent of one folder per run)")
    add_common(p)


def config_from(args: argparse.Namespace, case: str, guidance: str, out: Path,
                table: Path, params_path: Path) -> Any:
    from sim.mission import MissionConfig

    if not 0 <= args.monitor_port <= 65535:
        raise ValueError(f"--monitor-port {args.monitor_port} not in 0..65535")
    return MissionConfig(
        case=case, guidance=guidance, personality=args.personality, table_path=table,
        out_dir=out, params_path=params_path, wind=args.wind,
        speedup=1.0 if args.realtime else args.speedup, duration_s=args.duration,
        gcs_xyz=args.gcs, relay=not args.no_relay, monitor=not args.no_monitor,
        monitor_port=args.monitor_port, progress=not args.quiet,
        monitor_shot=Path(args.monitor_shot) if args.monitor_shot else None,
        overrides=tuple(args.overrides), faults=tuple(getattr(args, "faults", ())),
        no_fly_path=Path(args.no_fly) if getattr(args, "no_fly", None) else None,
        no_fly_via=getattr(args, "no_fly_via", "file"),
        no_fly_at=tuple(getattr(args, "no_fly_at", ())))


def resolve_inputs(args: argparse.Namespace) -> tuple[Path, Path]:
    """(params path, table path), building the cached table if needed."""
    from companion.params import ParamsError, default_params_path, load_params
    from sim.mission_table import ensure_table, table_ok

    params_path = Path(args.params) if args.params else default_params_path()
    try:
        load_params(params_path)
    except ParamsError as exc:
        raise ValueError(str(exc)) from None
    if args.table:
        table = Path(args.table)
        why = table_ok(table, params_path)
        if why is not None:
            raise ValueError(f"--table {table}: {why}")
        return params_path, table
    return params_path, ensure_table(params_path, progress=not args.quiet)


def fly_one(cfg: Any, plots: bool) -> dict[str, Any]:
    from sim.mission import run_mission
    from sim.mission_faults import add_to_report
    from sim.report import write_report

    run = run_mission(cfg)
    t = time.monotonic()
    try:
        doc = add_to_report(run, write_report(run, plots=plots))
    except Exception as exc:  # the flight happened: keep what we have, say what is missing
        from sim.report import write_minimal_report

        print(f"relay-sim mission: full report failed ({exc.__class__.__name__}: {exc}); "
              "writing the ground-truth figures only", file=sys.stderr)
        doc = write_minimal_report(run, f"{exc.__class__.__name__}: {exc}")
    doc["run"]["report_s"] = time.monotonic() - t
    return doc


def print_metrics(doc: dict[str, Any]) -> None:
    from sim.report import markdown

    print()
    print(markdown(doc).split("## Companions")[0].rstrip())
    print()


def plan(args: argparse.Namespace) -> tuple[tuple[str, ...], tuple[str, ...]] | None:
    """(cases, guidance laws) to fly as a set (``all``, ``--guidance both`` or ``--repeat``
    K > 1, with table2.md), or None for one plain run. ValueError for a combination that
    cannot be flown as a set."""
    laws = ("lvfg", "nmpc") if args.guidance in (None, "both") else (args.guidance,)
    if getattr(args, "no_fly", None) and (args.guidance in ("lvfg", "both")
                                          or (args.case == "all" and args.guidance is None)):
        raise ValueError("--no-fly needs --guidance nmpc: LVFG only turns away from no-fly zones "
                         "(no look-ahead)")
    if args.case == "all":
        return CASES, laws
    if args.guidance != "both" and args.repeat == 1:
        return None
    if args.case not in CASES:
        raise ValueError(f"--repeat and --guidance both need a built-in case ({', '.join(CASES)}) "
                         f"or 'all', not {args.case!r}")
    return (args.case,), laws if args.guidance == "both" else (args.guidance or "nmpc",)


def check_zones(args: argparse.Namespace) -> None:
    """A --no-fly file is valid on the default map (ValueError naming file, zone and key)
    before any table is built or process started."""
    if getattr(args, "no_fly_via", "file") == "gcs" and not getattr(args, "no_fly", None):
        raise ValueError("--no-fly-via gcs needs --no-fly FILE (the zone file relay-gcs no-fly "
                         "publishes)")
    if getattr(args, "no_fly_at", ()) and getattr(args, "no_fly_via", "file") != "gcs":
        raise ValueError("--no-fly-at needs --no-fly FILE --no-fly-via gcs (the zones change at "
                         "the GCS)")
    if getattr(args, "no_fly", None):
        from companion.no_fly import load_no_fly
        from gcs_bridge.urban import load_default_map
        from sim.mission_zones import check_schedule

        origin = load_default_map().origin
        load_no_fly(args.no_fly, origin)  # NoFlyError is a ValueError
        end = args.duration if getattr(args, "duration", None) else float("inf")
        check_schedule(tuple(getattr(args, "no_fly_at", ())), origin, end)


def run(args: argparse.Namespace) -> int:
    from sim.mission_procs import MissionError

    if args.report_from:
        return _remake(Path(args.report_from), plots=not args.no_plots)
    if args.case is None:
        print("relay-sim mission: give a CASE (case1, case2, case3, a route file, all) or "
              "--report-from DIR", file=sys.stderr)
        return 2
    try:
        flights = plan(args)
        check_zones(args)
    except ValueError as exc:
        print(f"relay-sim mission: {exc}", file=sys.stderr)
        return 2
    guidance = args.guidance or "nmpc"
    try:
        params_path, table = resolve_inputs(args)
        if flights is not None:
            return _fly_set(args, flights[0], flights[1], params_path, table)
        out = Path(args.out or f"build/missions/{Path(args.case).stem}-{guidance}-"
                                f"{args.personality}")
        cfg = config_from(args, args.case, guidance, out, table, params_path)
        doc = fly_one(cfg, plots=not args.no_plots)
    except (MissionError, ValueError, OSError) as exc:
        print(f"relay-sim mission: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("relay-sim mission: interrupted; every process stopped, logs kept",
              file=sys.stderr)
        return 130
    print_metrics(doc)
    print(f"report: {out}/report.md (metrics.json, plots/, logs/, tlogs/)")
    return 0


def _remake(folder: Path, plots: bool) -> int:
    from sim.mission import load_run
    from sim.mission_procs import MissionError
    from sim.report import write_report

    try:
        from sim.mission_faults import add_to_report

        run = load_run(folder)
        doc = add_to_report(run, write_report(run, plots=plots))
    except (MissionError, ValueError, OSError) as exc:
        print(f"relay-sim mission: {exc}", file=sys.stderr)
        return 1
    print_metrics(doc)
    print(f"report: {folder}/report.md")
    return 0


Records = dict[tuple[str, str], list[dict[str, Any]]]


def _fly_set(args: argparse.Namespace, cases: tuple[str, ...], laws: tuple[str, ...],
             params_path: Path, table: Path) -> int:
    """Fly every case x law ``args.repeat`` times, interleaved; write table2.md/.json."""
    from sim.mission_repeat import flight_order

    k = args.repeat
    name = "all" if args.case == "all" else f"{args.case}-{'both' if len(laws) > 1 else laws[0]}"
    root = Path(args.out or f"build/missions/{name}-{args.personality}")
    order = flight_order(cases, laws, k)
    records: Records = {(c, g): [] for c in cases for g in laws}
    failed: list[str] = []
    t0 = time.monotonic()
    try:
        for i, (r, case, guidance) in enumerate(order):
            tag = f"{case}-{guidance}" if k == 1 else f"run{r}/{case}-{guidance}"
            out = root / tag
            what = f"{case} {guidance.upper()} ({args.personality}) -> {out}"
            if k == 1:
                print(f"=== {what}", flush=True)
            else:
                left = ""
                if i:
                    mins = (time.monotonic() - t0) / i * (len(order) - i) / 60.0
                    left = f", about {mins:.0f} min left" if mins >= 1 else ", under 1 min left"
                print(f"=== run {r}/{k} {what}  [flight {i + 1} of {len(order)}{left}]",
                      flush=True)
            cfg = config_from(args, case, guidance, out, table, params_path)
            if cfg.monitor_shot is not None:  # one picture per run, in that run's folder
                cfg = replace(cfg, monitor_shot=out / cfg.monitor_shot.name)
            try:
                doc = fly_one(cfg, plots=not args.no_plots)
            except Exception as exc:  # one failed run must not lose the others
                print(f"relay-sim mission: {case} {guidance}"
                      f"{'' if k == 1 else f' run {r}'} failed: {exc}", file=sys.stderr)
                failed.append(tag)
                records[(case, guidance)].append(
                    {"run": r, "dir": str(out), "failed": f"{exc.__class__.__name__}: {exc}"})
                continue
            records[(case, guidance)].append({"run": r, "dir": str(out),
                                              "metrics": doc["metrics"]})
            print_metrics(doc)
    except KeyboardInterrupt:
        _write_tables(root, args, cases, laws, records)
        print(f"relay-sim mission: interrupted; {root}/table2.md has the runs that finished",
              file=sys.stderr)
        raise
    text = _write_tables(root, args, cases, laws, records)
    print(text)
    print(f"all runs in {time.monotonic() - t0:.0f} s wall; {root}/table2.md")
    if failed:
        print(f"relay-sim mission {args.case}: failed runs: {', '.join(failed)}",
              file=sys.stderr)
        return 1
    return 0


def _write_tables(root: Path, args: argparse.Namespace, cases: tuple[str, ...],
                  laws: tuple[str, ...], records: Records) -> str:
    """ROOT/table2.md and table2.json; return the Markdown. One run each: as always (this
    run's figure, the paper's in brackets); K > 1: medians (:func:`table2_repeat_text`)."""
    from sim.report import table2_side_by_side

    head = (f"SITL Table II ({args.personality}, JSBSim + autopilot emulator, separate "
            f"processes)")
    root.mkdir(parents=True, exist_ok=True)
    if args.repeat == 1:
        rows = {key: rec[0]["metrics"] for key, rec in records.items()
                if rec and "metrics" in rec[0]}
        text = (f"{head}; this project's figure first, the paper's in brackets\n\n"
                + table2_side_by_side(rows, cases, laws))
        blob: Any = {f"{c}-{g}": v for (c, g), v in rows.items()}
    else:
        text, blob = table2_repeat_text(head, args.repeat, records, cases, laws)
    (root / "table2.md").write_text(text)
    (root / "table2.json").write_text(json.dumps(blob, indent=2, default=str) + "\n")
    return text


def table2_repeat_text(head: str, k: int, records: Records, cases: tuple[str, ...],
                       laws: tuple[str, ...]) -> tuple[str, dict[str, Any]]:
    """(table2.md text, table2.json document) of K runs per case and law."""
    from sim.mission_repeat import aggregate
    from sim.report import table2_repeated

    aggs = {key: aggregate([r.get("metrics") for r in rec]) for key, rec in records.items()
            if rec}
    text = (f"{head}: {k} runs of each, interleaved (run 1 of every case, then run 2, ...). "
            "Per cell the median over the runs that finished, [min-max] over them, the "
            "paper's figure in brackets last. Out of communication: the median sample "
            "counts UAV1/UAV2 (both), each its own median, their ranges, and in how many "
            "runs both UAVs were out at the same sample at least once.\n\n"
            + table2_repeated(aggs, cases, laws) + "\n## Out of communication per run\n\n")
    for (c, g), rec in records.items():
        each = []
        for r in rec:
            oc = (r.get("metrics") or {}).get("out_of_comm")
            each.append(f"{oc[0]}/{oc[1]} ({oc[2]})" if isinstance(oc, list | tuple)
                        and len(oc) == 3 else ("failed" if "failed" in r else "-"))
        text += f"- {c} {g.upper()}: {', '.join(each) or 'not flown'}\n"
    blob = {"repeat": k, "runs": {f"{c}-{g}": rec for (c, g), rec in records.items()},
            "medians": {f"{c}-{g}": a.as_json() for (c, g), a in aggs.items()}}
    return text, blob
