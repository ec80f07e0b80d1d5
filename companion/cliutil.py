"""A tiny sub-command dispatcher shared by the three console scripts.

Each sub-command is a module with ``add_arguments(parser)`` and ``run(args) -> int``,
imported only when it is chosen, so ``relay-gcs --help`` stays fast and the board never
imports a ground-side dependency it does not need.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Mapping, Sequence


def dispatch(
    prog: str,
    description: str,
    commands: Mapping[str, tuple[str, str]],
    argv: Sequence[str] | None = None,
) -> int:
    """``commands``: name -> (module path, one-line help)."""
    parser = argparse.ArgumentParser(prog=prog, description=description)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    args_list = list(sys.argv[1:] if argv is None else argv)
    chosen = next((a for a in args_list if not a.startswith("-")), None)
    for name, (module, help_text) in commands.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name == chosen:
            mod = importlib.import_module(module)
            mod.add_arguments(p)
            p.set_defaults(_run=mod.run)
    args = parser.parse_args(args_list)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    try:
        return int(args._run(args) or 0)
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130


def env_flag(name: str, value: str | bool) -> bool:
    """An on/off setting that may come from the environment variable ``name``: 1/yes/true/on
    (any case) is on; empty, 0/no/false/off off; anything else a ValueError naming it (not
    guessed)."""
    if isinstance(value, bool):
        return value
    v = value.strip().lower()
    if v in ("", "0", "no", "false", "off"):
        return False
    if v in ("1", "yes", "true", "on"):
        return True
    raise ValueError(f"${name}={value!r} is not 1/yes/true/on or 0/no/false/off")
