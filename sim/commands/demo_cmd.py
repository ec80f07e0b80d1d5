"""``relay-sim demo`` (what ``make demo`` runs): the paper's Case 1 in SITL, one command.

Builds or reuses the orbit table for the default map (cached under ``build/tables`` by map
and parameter hash), then flies Case 1 with the NMPC and the ArduPlane personality as
separate processes over loopback sockets (the simulator world with two following UAVs and
the relay UAV, the GCS convoy publisher, one companion per following UAV, the operator
monitor), prints progress and the monitor's address while it flies, then Table II for the
run and where the report is.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from sim.commands import mission_cmd


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--case", default="case1", help="case to fly (default case1)")
    p.add_argument("--guidance", choices=["nmpc", "lvfg"], default="nmpc")
    p.add_argument("--out", default="build/demo", help="report folder (default build/demo)")
    mission_cmd.add_common(p)


def run(args: argparse.Namespace) -> int:
    from sim.mission_procs import MissionError

    print(f"convoy-relay demo: {args.case} in SITL ({args.guidance.upper()}, "
          f"{args.personality}); Ctrl-C stops everything cleanly", flush=True)
    try:
        params_path, table = mission_cmd.resolve_inputs(args)
        out = Path(args.out)
        cfg = mission_cmd.config_from(args, args.case, args.guidance, out, table, params_path)
        doc = mission_cmd.fly_one(cfg, plots=not args.no_plots)
    except (MissionError, ValueError, OSError) as exc:
        print(f"relay-sim demo: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("relay-sim demo: interrupted; every process stopped, logs kept", file=sys.stderr)
        return 130
    mission_cmd.print_metrics(doc)
    url = doc["run"].get("monitor_url") or "(not served)"
    print(f"operator monitor was at {url} (it stops with the mission; "
          "`relay-gcs monitor` serves it for a live system)")
    print(f"report: {out}/report.md  plots: {out}/plots/  logs: {out}/logs/  "
          f"tlogs: {out}/tlogs/")
    return 0
