"""``relay-companion install-service [--prefix DIR] [--dry-run]``: install the systemd unit,
the journald size caps and the configuration skeleton under /etc/convoy-relay/.

Existing configuration files are kept (``--force-config`` replaces them); the unit and the
journald drop-in are always replaced. ``--prefix`` stages the tree in a folder (DESTDIR
style: the paths inside the files stay /etc/...).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from companion.deploy import InstallError, apply_plan, next_steps, plan_install


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--prefix", default="/", help="install root (default /); e.g. a staging folder")
    p.add_argument("--dry-run", action="store_true", help="print what would be written, write nothing")
    p.add_argument("--bin", default=None,
                   help="absolute path of relay-companion for ExecStart (default: this venv's)")
    p.add_argument("--params", default=None,
                   help="parameter file to install as params.toml (default: params/default.toml)")
    p.add_argument("--force-config", action="store_true",
                   help="replace existing companion.env, zenoh.json5 and params.toml")
    p.add_argument("--show-unit", action="store_true", help="also print the unit file")


def run(args: argparse.Namespace) -> int:
    root = Path(args.prefix)
    try:
        plan = plan_install(root, args.bin, args.params, args.force_config)
    except InstallError as exc:
        print(f"relay-companion install-service: {exc}", file=sys.stderr)
        return 2
    if not args.dry_run and str(root) == "/" and os.geteuid() != 0:
        print("relay-companion install-service: writing under /etc needs root "
              "(sudo), or use --prefix DIR / --dry-run", file=sys.stderr)
        return 2
    verb = "would" if args.dry_run else "will"
    print(f"install-service into {root} ({'dry run' if args.dry_run else 'writing'}):")
    for f in plan:
        what = {"write": "write", "replace": "replace", "keep": "keep (exists; --force-config "
                "to replace)", "mkdir": "create dir"}[f.action]
        print(f"  {what:<12} {f.target}" + ("" if f.target == Path(f.final_path) else
                                             f"   (-> {f.final_path} on the board)"))
    if args.show_unit or args.dry_run:
        unit = next(f for f in plan if f.final_path.endswith(".service"))
        print(f"\n--- {unit.final_path} ---\n{unit.content}")
    if args.dry_run:
        print(f"dry run: nothing written ({verb} write {sum(f.action != 'keep' for f in plan)} entries)")
        return 0
    try:
        apply_plan(plan)
    except InstallError as exc:
        print(f"relay-companion install-service: {exc}", file=sys.stderr)
        return 1
    print("done. Next:")
    for step in next_steps(root):
        print(f"  {step}")
    return 0
