"""The orbit table a mission flies with: built once per map and parameter set, then reused.

Cached as ``build/tables/<map>-<map hash[:12]>-<params hash[:12]>.tbl``; a cached file is
reused only if it loads cleanly (version, checksum) with the expected map and parameter
hashes and was fitted with the builder's current default GP kernels; otherwise it is rebuilt with ``relay-gcs tables build`` into a temporary file that
replaces the cache atomically, so an interrupted build never leaves a half table behind.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from sim.mission_procs import MissionError, script

DEFAULT_CACHE = Path("build/tables")
# the name docs/tables.md builds the default map's table under: reused when its hashes match
ADOPT = "delfshaven.tbl"


def cached_table_path(params_path: Path, cache_dir: Path = DEFAULT_CACHE) -> Path:
    from companion.orbit_table import table_params_hash
    from companion.params import load_params
    from gcs_bridge.urban import load_default_map

    umap = load_default_map()
    ph = table_params_hash(load_params(params_path))
    return cache_dir / f"default-{umap.map_hash[:12]}-{ph[:12]}.tbl"


def table_ok(path: Path, params_path: Path) -> str | None:
    """None if ``path`` is a good table for the default map and these params, else why not."""
    from companion.orbit_table import OrbitTable, TableError, table_params_hash
    from companion.params import load_params
    from gcs_bridge.tables_gp import KERNEL_CENTRE, KERNEL_HEIGHT
    from gcs_bridge.urban import load_default_map

    if not path.is_file():
        return f"{path} does not exist"
    try:
        with OrbitTable.load(path, expected_map_hash=load_default_map().map_hash,
                             expected_params_hash=table_params_hash(load_params(params_path))
                             ) as t:
            gp = t.header.get("gp", {})
            # same map and params, but fitted by an older builder (e.g. the squared-
            # exponential kernel before the Matern default): rebuild, do not fly it
            built = (gp.get("kernel_height", "rbf"), gp.get("kernel_centre", "rbf"))
            if built != (KERNEL_HEIGHT, KERNEL_CENTRE):
                return (f"{path} was fitted with kernels {built[0]}/{built[1]}, the builder's "
                        f"default is now {KERNEL_HEIGHT}/{KERNEL_CENTRE}")
            return None
    except TableError as exc:
        return str(exc)


def ensure_table(params_path: Path, cache_dir: Path = DEFAULT_CACHE, workers: int = 2,
                 progress: bool = True) -> Path:
    """The cached table for the default map and ``params_path``, building it if needed."""
    path = cached_table_path(params_path, cache_dir)
    why = table_ok(path, params_path)
    if why is None:
        if progress:
            print(f"orbit table: reusing {path} (same map and parameter hashes)", flush=True)
        return path
    other = cache_dir / ADOPT
    if table_ok(other, params_path) is None:  # built by hand with the documented command
        if progress:
            print(f"orbit table: reusing {other} (same map and parameter hashes)", flush=True)
        return other
    cache_dir.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".tmp{os.getpid()}.tbl")
    if progress:
        print(f"orbit table: building {path} ({why}); first run only", flush=True)
    t0 = time.monotonic()
    argv = [*script("relay-gcs"), "tables", "build", "--out", str(tmp), "--params",
            str(params_path), "--workers", str(workers)]
    if not progress:
        argv.append("--no-progress")
    proc = subprocess.Popen(argv, stdout=None if progress else subprocess.DEVNULL,
                            stderr=None if progress else subprocess.PIPE,
                            start_new_session=True)  # its worker pool dies with it
    try:
        _, err_b = proc.communicate()
        if proc.returncode != 0:
            err = (err_b or b"").decode(errors="replace")[-2000:]
            raise MissionError(f"relay-gcs tables build failed (exit {proc.returncode}) {err}")
        why = table_ok(tmp, params_path)
        if why is not None:
            raise MissionError(f"the freshly built table is not usable: {why}")
        os.replace(tmp, path)
    finally:
        if proc.poll() is None:
            for sig in (signal.SIGINT, signal.SIGKILL):
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.killpg(proc.pid, sig)
                with contextlib.suppress(subprocess.TimeoutExpired):
                    proc.wait(3.0)
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, signal.SIGKILL)
        tmp.unlink(missing_ok=True)
    if progress:
        print(f"orbit table: built in {time.monotonic() - t0:.0f} s -> {path}", flush=True,
              file=sys.stdout)
    return path
