"""``relay-companion params [--params P]``: validate a parameter file and print it."""

from __future__ import annotations

import argparse
import json
import sys

from companion.params import ParamsError, default_params_path, load_params


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--params", default=None, help="TOML parameter file (default: params/default.toml)")


def run(args: argparse.Namespace) -> int:
    path = args.params or default_params_path()
    try:
        params = load_params(path)
    except ParamsError as exc:
        print(f"relay-companion: {exc}", file=sys.stderr)
        return 2
    print(json.dumps({"source": params.source, "hash": params.hash(), **params.section_dict()}, indent=2))
    return 0
