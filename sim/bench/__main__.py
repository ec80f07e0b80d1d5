"""Run every benchmark module, write ``bench-results/<name>.json`` and print a table.

``python -m sim.bench [--quick] [NAME ...]``
"""

from __future__ import annotations

import argparse
import importlib
import json
import pkgutil
import platform
import sys
import time
from pathlib import Path

import sim.bench as pkg


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sim.bench")
    ap.add_argument("names", nargs="*", help="benchmark names (default: all), e.g. feasible")
    ap.add_argument("--quick", action="store_true", help="smaller samples (smoke run)")
    ap.add_argument("--out", default="bench-results", help="output folder")
    args = ap.parse_args(argv)
    found = sorted(m.name[len("bench_"):] for m in pkgutil.iter_modules(pkg.__path__) if m.name.startswith("bench_"))
    names = args.names or found
    unknown = [n for n in names if n not in found]
    if unknown:
        print(f"unknown benchmark {unknown[0]!r}; known: {', '.join(found)}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows: list[list[str]] = []
    for name in names:
        mod = importlib.import_module(f"sim.bench.bench_{name}")
        print(f">> bench {name} ...", flush=True)
        t0 = time.perf_counter()
        res = mod.run(quick=args.quick)
        res["_meta"] = {
            "command": f"python -m sim.bench {name}" + (" --quick" if args.quick else ""),
            "wall_s": round(time.perf_counter() - t0, 2),
            "machine": platform.machine(),
            "python": platform.python_version(),
            "when": time.strftime("%Y-%m-%d %H:%M:%S"),
        }
        (out / f"{name}.json").write_text(json.dumps(res, indent=2, default=float))
        rows += [[name, str(r[0]), str(r[1]), str(r[2])] for r in res.get("table", [])]
    width = [max(len(r[i]) for r in [*rows, ["bench", "metric", "value", "unit"]]) for i in range(4)]
    for r in [["bench", "metric", "value", "unit"], *rows]:
        print("  ".join(c.ljust(w) for c, w in zip(r, width)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
